"""What the vehicle's protocol tells its driver: one small frozen dataclass per thing that happened.

The driver takes them from :meth:`vehicle.protocol.VehicleProtocol.next_event` and matches on the
type: :class:`ComputeFrame` asks it to capture a frame and compute it (the vehicle part of the
model, or the whole model onboard), :class:`FrameEnded` carries the one result of every frame,
:class:`FallbackEntered` and :class:`FallbackLeft` are the controller's changes of mode, and
:class:`ReplyDropped` says a message from the network was not used (and why).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the controller imports this module for its own events
    from vehicle.controller import FrameResult


@dataclass(frozen=True)
class ComputeFrame:
    """A cycle started: capture the inputs at ``capture_time`` and compute frame ``seq``.

    Hybrid (``onboard`` false): run the vehicle part up to ``split`` at ``precision`` and hand the
    frame's bytes back with ``frame_encoded``. Onboard: run the whole model and hand the result
    back with ``onboard_done``. A failure is handed back with ``compute_failed``."""

    seq: int
    capture_time: float
    deadline: float
    config: str
    split: int | None
    precision: str | None
    onboard: bool
    fallback: bool  # onboard because the cloud went silent
    probe: bool  # a probe was queued this cycle (in fallback)


@dataclass(frozen=True)
class FrameEnded:
    """A frame ended (delivered, late, lost or failed); exactly one per :class:`ComputeFrame`."""

    result: FrameResult


@dataclass(frozen=True)
class FallbackEntered:
    """The cloud was silent for ``silent_cycles`` cycles: the vehicle runs onboard from ``at``."""

    at: float
    silent_cycles: int


@dataclass(frozen=True)
class FallbackLeft:
    """The cloud answered again at ``at``: the vehicle is back to hybrid from the next cycle."""

    at: float


@dataclass(frozen=True)
class ReplyDropped:
    """A reply from the network was not used; ``reason`` is the counter it went to."""

    at: float
    reason: str


ControllerEvent = FallbackEntered | FallbackLeft
Event = ComputeFrame | FrameEnded | FallbackEntered | FallbackLeft | ReplyDropped
