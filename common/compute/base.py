"""The compute engines' interface: what a node asks of its compute, and what it gets back.

A vehicle engine encodes a frame (:meth:`VehicleEngine.encode`) or runs the whole perception on
board (:meth:`VehicleEngine.onboard`); a cloud engine turns frame bytes into a CPM
(:meth:`CloudEngine.process`). Each result carries its stage timings (ms, named as the profile's
components are) and ``duration_s``: how long the work takes. The torch engine measured it (the work
is done when it returns); the emulated engine drew it, and the caller makes it pass: a live driver
waits out what is left of it, a simulator moves its virtual clock.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

#: The engine names, as ``--engine`` takes them: ``torch`` (the model in eager torch),
#: ``onnx`` (its parts on ONNX Runtime), ``torch-compiled`` (BatchNorm folded, channels-last,
#: ``torch.compile``), ``emulated`` (a profile's times, no model).
ENGINES: tuple[str, ...] = ("torch", "onnx", "torch-compiled", "emulated")
EngineName = Literal["torch", "onnx", "torch-compiled", "emulated"]
#: The engines that compute with the model (all but ``emulated``).
MODEL_ENGINES: tuple[str, ...] = ("torch", "onnx", "torch-compiled")
#: The (vehicle, cloud) engines when the fastest are asked for, measured on this project's CPU
#: (``bevsplit bench engines``): ONNX Runtime on the vehicle part; in the cloud ONNX Runtime's
#: backbone graph with the BEV head in torch on the fused attention kernel.
FASTEST_ENGINES: tuple[str, str] = ("onnx", "onnx")
#: Without onnxruntime: the folded, channels-last torch parts on both (faster than eager).
FALLBACK_ENGINES: tuple[str, str] = ("torch-compiled", "torch-compiled")


def fastest_engines() -> tuple[str, str, str | None]:
    """The fastest (vehicle, cloud) engines available here and, when they are not the first
    choice, why (one line). Looks for onnxruntime without importing it."""
    if importlib.util.find_spec("onnxruntime") is not None:
        return (*FASTEST_ENGINES, None)
    return (
        *FALLBACK_ENGINES,
        "onnxruntime is not installed: both nodes use the torch-compiled engine "
        "(pip install -e '.[onnx]')",
    )


@dataclass(frozen=True)
class LocalResult:
    """The vehicle part of one frame: the frame's bytes and the local stage timings (ms)."""

    frame: bytes
    timings: Mapping[str, float]
    duration_s: float


@dataclass(frozen=True)
class OnboardResult:
    """The whole perception on board: the CPM segments, their object count, the timings (ms)."""

    cpm: tuple[bytes, ...]
    objects: int
    timings: Mapping[str, float]
    duration_s: float


@dataclass(frozen=True)
class CloudResult:
    """The cloud part of one verified frame (vehicle id and seq from its header)."""

    vehicle_id: int
    seq: int
    cpm: tuple[bytes, ...]
    objects: int
    timings: Mapping[str, float]
    duration_s: float


class CloudFailure(ValueError):
    """A frame the cloud engine refuses for its content (it verified, but its configuration is
    not one the engine can compute); the node counts it as bad content."""


class VehicleEngine(Protocol):
    name: str

    def prepare(self) -> bool:
        """Do the next frame's preparation while the loop is idle; True if there was work."""
        ...

    def warmup(self) -> None: ...

    def encode(
        self, *, seq: int, split: int, precision: str, capture_time: float, send_time: float
    ) -> LocalResult: ...

    def onboard(self, *, seq: int, precision: str | None, capture_time: float) -> OnboardResult:
        """The whole perception on board (``precision``: the onboard row's, None for the
        fallback, which runs the model as it is)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The engine's settings for the run's summary (its ``name`` included)."""
        ...

    def close(self) -> None: ...


class CloudEngine(Protocol):
    name: str

    def warmup(self) -> None: ...

    def process(self, data: bytes, vehicle_id: int) -> CloudResult:
        """Verify and compute one frame; ``FrameDecodeError`` for a frame that fails
        verification, another ``ValueError`` for content that does not fit."""
        ...

    def forget(self, vehicle_id: int) -> None:
        """Drop what is kept per vehicle (the model's history)."""
        ...

    def describe(self) -> dict[str, Any]: ...

    def close(self) -> None: ...
