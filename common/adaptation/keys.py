"""The names of configurations: a precision type and the configuration key (split, precision).

A configuration is identified by where the model is split and at which precision the features
travel, or by running the whole model on the vehicle. Its key spells it the way profiles,
telemetry, evaluation summaries and the README do:

- ``split=S,fpQ``: hybrid, the vehicle runs the backbone to block ``S`` at precision ``fpQ``;
- ``onboard,fpQ``: the whole model on the vehicle at precision ``fpQ`` (a profile's onboard rows);
- ``onboard``: the whole model on the vehicle, precision not stated (the vehicle's fallback).

:meth:`ConfigKey.parse` reads exactly these spellings and ``str`` writes them back, so
``str(ConfigKey.parse(s)) == s`` for every valid ``s``. This module is the lowest layer that needs
either name; the codec, the wire and the model import them from here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import total_ordering
from typing import Literal, get_args

#: A feature precision, the model's compute precision on the vehicle and the codec's quantization.
Precision = Literal["fp32", "fp16", "fp8"]
#: Every precision, most accurate first (the order of profiles and reports).
PRECISIONS: tuple[Precision, ...] = get_args(Precision)

ONBOARD = "onboard"
_MAX_QUOTED = 60  # characters of bad input quoted in an error
_HYBRID = re.compile(r"split=([1-9][0-9]{0,5}),(fp[0-9]+)")
_ONBOARD = re.compile(r"onboard(?:,(fp[0-9]+))?")


def _quote(text: str) -> str:
    """``text`` for an error message, bounded."""
    if len(text) <= _MAX_QUOTED:
        return repr(text)
    return repr(text[:_MAX_QUOTED]) + f" (and {len(text) - _MAX_QUOTED} more characters)"


def parse_precision(text: object) -> Precision:
    """``text`` as a :data:`Precision`; ``ValueError`` naming it and the valid values otherwise."""
    if isinstance(text, str) and text in PRECISIONS:
        return text  # type: ignore[return-value]
    shown = _quote(text) if isinstance(text, str) else repr(type(text).__name__)
    raise ValueError(f"unknown precision {shown}; expected one of {', '.join(PRECISIONS)}")


@total_ordering
@dataclass(frozen=True)
class ConfigKey:
    """One configuration: ``split`` (``None``: the whole model onboard) and ``precision``.

    Hybrid keys need a split >= 1 and a precision; onboard keys may leave the precision out.
    Keys are hashable and ordered: hybrid by split, then precision (most accurate first), onboard
    after every hybrid key.
    """

    split: int | None
    precision: Precision | None = None

    def __post_init__(self) -> None:
        if self.split is not None:
            if type(self.split) is not int or self.split < 1:
                raise ValueError(f"a split is an integer >= 1, got {self.split!r}")
            if self.precision is None:
                raise ValueError(f"split={self.split} needs a precision")
        if self.precision is not None:
            parse_precision(self.precision)

    @classmethod
    def hybrid(cls, split: int, precision: Precision) -> ConfigKey:
        return cls(split, precision)

    @classmethod
    def onboard(cls, precision: Precision | None = None) -> ConfigKey:
        return cls(None, precision)

    @classmethod
    def parse(cls, text: str) -> ConfigKey:
        """Read ``split=S,fpQ``, ``onboard,fpQ`` or ``onboard``; ``ValueError`` naming ``text``."""
        if not isinstance(text, str):
            raise ValueError(f"a configuration key is a string, got {type(text).__name__}")
        m = _HYBRID.fullmatch(text)
        try:
            if m is not None:
                return cls(int(m.group(1)), parse_precision(m.group(2)))
            m = _ONBOARD.fullmatch(text)
            if m is not None:
                q = m.group(1)
                return cls(None, None if q is None else parse_precision(q))
        except ValueError as exc:
            raise ValueError(f"bad configuration key {_quote(text)}: {exc}") from None
        raise ValueError(
            f"bad configuration key {_quote(text)}; expected 'split=S,fpQ', 'onboard,fpQ' "
            f"or 'onboard' (Q one of {', '.join(p[2:] for p in PRECISIONS)})"
        )

    @property
    def is_onboard(self) -> bool:
        return self.split is None

    @property
    def mode(self) -> Literal["hybrid", "onboard"]:
        return "onboard" if self.split is None else "hybrid"

    def __str__(self) -> str:
        if self.split is not None:
            return f"split={self.split},{self.precision}"
        return ONBOARD if self.precision is None else f"{ONBOARD},{self.precision}"

    def _order(self) -> tuple[int, int, int]:
        q = -1 if self.precision is None else PRECISIONS.index(self.precision)
        return (self.split is None, self.split or 0, q)

    def __lt__(self, other: object) -> bool:
        if not isinstance(other, ConfigKey):
            return NotImplemented
        return self._order() < other._order()
