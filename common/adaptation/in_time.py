"""Accuracy that arrives in time: the second measure beside the paper's mean accuracy.

The paper scores every step with the accuracy of the configuration it ran, whatever the latency
(``mean_accuracy``). The *accuracy in time* scores a frame that met ``lat_max`` with its
configuration's accuracy, and a late or lost frame with the accuracy of the vehicle's onboard
result for it when the vehicle has one (the rule's ``fallback``), else 0.

This project's vehicle (:mod:`vehicle.controller`) keeps no onboard result for a frame it sent to
the cloud: a frame that misses ``lat_max`` is abandoned, and the vehicle runs the whole model
onboard only after ``fallback_after`` silent cycles (those onboard frames are then scored like any
other frame, by their own latency). Its runs therefore score a late or lost frame 0
(:data:`ZERO_RULE`); an evaluation may name a fallback configuration to ask what an onboard
result computed beside every hybrid frame would add.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InTimeRule:
    """What a late or lost frame scores: ``fallback_accuracy`` of ``fallback`` (a configuration
    key's string) when the fallback itself is in time, else 0; no fallback: always 0."""

    fallback: str | None = None
    fallback_accuracy: float = 0.0

    @property
    def name(self) -> str:
        return "zero" if self.fallback is None else f"fallback:{self.fallback}"

    def describe(self) -> str:
        """One line for summaries and captions."""
        if self.fallback is None:
            return (
                "late or lost frames score 0: the vehicle keeps no onboard result for a frame "
                "it sent to the cloud"
            )
        return (
            f"late or lost frames score {self.fallback}'s accuracy "
            f"({self.fallback_accuracy:g}) when that onboard result is in time, else 0"
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "rule": self.name,
            "fallback": self.fallback,
            "fallback_accuracy": self.fallback_accuracy if self.fallback else None,
            "description": self.describe(),
        }


#: The rule of this project's vehicle: a late or lost frame scores 0.
ZERO_RULE = InTimeRule()


def in_time_scores(
    accuracy: Sequence[float] | np.ndarray,
    on_time: Sequence[bool] | np.ndarray,
    rule: InTimeRule = ZERO_RULE,
    fallback_on_time: Sequence[bool] | np.ndarray | None = None,
) -> np.ndarray:
    """Each frame's score: its accuracy when on time, else the rule's fallback (when that fallback
    was in time for the frame: ``fallback_on_time``, all true when not given) or 0."""
    acc = np.asarray(accuracy, dtype=np.float64)
    ok = np.asarray(on_time, dtype=bool)
    if acc.shape != ok.shape:
        raise ValueError(f"accuracy {acc.shape} and on_time {ok.shape} differ in shape")
    late = np.zeros_like(acc)
    if rule.fallback is not None:
        fb_ok = np.ones_like(ok) if fallback_on_time is None else np.asarray(fallback_on_time, bool)
        late = np.where(fb_ok, rule.fallback_accuracy, 0.0)
    return np.where(ok, acc, late)


def mean_in_time(
    accuracy: Sequence[float] | np.ndarray,
    on_time: Sequence[bool] | np.ndarray,
    rule: InTimeRule = ZERO_RULE,
    fallback_on_time: Sequence[bool] | np.ndarray | None = None,
) -> float | None:
    """The accuracy in time over the frames (``None`` for no frames)."""
    scores = in_time_scores(accuracy, on_time, rule, fallback_on_time)
    return float(scores.mean()) if scores.size else None
