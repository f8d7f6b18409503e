"""Where the model computes (``--device cpu|cuda|cuda:N``) and how its stages are timed there.

- :func:`parse_device` checks the spelling only (no torch import: the nodes' settings call it);
  :func:`resolve_device` then asks torch whether the device exists, and refuses in one line
  naming the option when it does not (a CPU build of torch, or ``cuda:3`` on a one-GPU machine).
- :class:`StageClock` reads the wall clock for stage timings. On a CUDA device every read first
  waits for the work queued on it (``torch.cuda.synchronize``): kernels run asynchronously, so
  an unsynchronised timer would time their launch, and the next stage would be charged for
  them. On the CPU a read is ``time.perf_counter()`` alone.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Any

#: The option's help text, shared by every command that takes a device.
DEVICE_HELP = "Where the model computes: cpu, cuda or cuda:N (a CUDA build of torch; README, GPU)."

_DEVICE_RE = re.compile(r"(cpu|cuda)(?::(\d{1,3}))?")
_MAX_QUOTE = 40  # characters of a bad device name quoted in an error


class DeviceError(ValueError):
    """A device that is misspelt or not available (the message names the option)."""


def _quote(text: str) -> str:
    return repr(text) if len(text) <= _MAX_QUOTE else repr(text[:_MAX_QUOTE]) + "..."


def parse_device(text: str, option: str | None = "--device") -> str:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (spaces and case ignored); :class:`DeviceError`
    otherwise, naming ``option`` and the value (neither when ``option`` is None: the settings'
    error lines add both). Checks the spelling, not whether the device exists."""
    name = str(text).strip().lower()
    m = _DEVICE_RE.fullmatch(name)
    if m is None or (m.group(1) == "cpu" and m.group(2) is not None):
        what = "expected cpu, cuda or cuda:N"
        if option is None:
            raise DeviceError(what)
        raise DeviceError(f"{option}: {what}, got {_quote(str(text))}")
    return name


def resolve_device(text: str, option: str = "--device", *, cuda: Any = None):
    """The ``torch.device`` of ``text``, checked against this torch build and machine.

    ``cuda`` stands in for ``torch.cuda`` (``is_available()``, ``device_count()``) in tests.
    """
    import torch  # lazy: heavy, and the settings that parse a device do not need it

    name = parse_device(text, option)
    if name == "cpu":
        return torch.device("cpu")
    cuda = torch.cuda if cuda is None else cuda
    if not cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
        raise DeviceError(
            f"{option} {name}: no CUDA device is available (torch {torch.__version__}, "
            f"{build}); use {option} cpu, or install torch's CUDA build (README, GPU)"
        )
    index = int(name.partition(":")[2] or 0)
    count = int(cuda.device_count())
    if index >= count:
        raise DeviceError(f"{option} {name}: this machine has {count} CUDA device(s)")
    return torch.device("cuda", index)


def describe_device(device: Any) -> str:
    """``cpu`` or ``cuda:N (GPU name)``: what a profile's source and a node's summary state."""
    import torch  # lazy: see resolve_device

    dev = torch.device(device)
    if dev.type != "cuda":
        return str(dev)
    index = dev.index if dev.index is not None else torch.cuda.current_device()
    return f"cuda:{index} ({torch.cuda.get_device_name(index)})"


class StageClock:
    """Seconds for stage timings; ``synchronize`` (if any) runs before every read."""

    def __init__(
        self,
        synchronize: Callable[[], None] | None = None,
        perf_counter: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._synchronize = synchronize
        self._perf_counter = perf_counter

    @property
    def synchronized(self) -> bool:
        return self._synchronize is not None

    def now(self) -> float:
        if self._synchronize is not None:
            self._synchronize()
        return self._perf_counter()


def stage_clock(device: Any = None) -> StageClock:
    """The clock for work on ``device`` (a ``torch.device``, a name, or None for the CPU)."""
    if device is None or str(device) == "cpu":
        return StageClock()
    import torch  # lazy: see resolve_device

    dev = torch.device(device)
    if dev.type != "cuda":
        return StageClock()
    return StageClock(lambda: torch.cuda.synchronize(dev))
