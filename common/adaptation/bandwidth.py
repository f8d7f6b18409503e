"""Sans-IO uplink bandwidth estimators: ``update(sample, now)`` / ``estimate(now)``.

A sample is a measured rate (Mbit/s) at time ``now`` (seconds), e.g. the goodput of one frame's
fragment train. Before the first sample an estimator returns its ``prior`` (default 0: nothing is
known, so assume the link is dead). Zero samples are valid (a dead link).

``update`` takes a real number, finite and >= 0, at a finite ``now``; anything else is a
programming error of the caller and raises ``ValueError`` naming the estimator and the value. It
is the caller's job to measure: the vehicle checks a sample from the network where it is made
(:meth:`common.wire.reply.Arrival.goodput`) and where it is used
(:class:`vehicle.controller.VehicleController`), and feeds only good ones. Every finite sample
>= 0 is handled without overflow (a harmonic mean over samples near 0 is 0).

- ``oracle``: the true value at ``now`` from a callable (the paper assumes a reliable estimator);
- ``last``: the last sample;
- ``ewma``: exponentially weighted moving average with a half-life in seconds (time-aware, so
  irregular sampling weighs samples by their age);
- ``harmonic``: harmonic mean of the last ``k`` samples, as MPC-style video adaptation uses; one
  zero sample in the window makes it 0;
- ``conservative``: a low quantile of the last ``window`` samples, for latency-critical use.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from collections.abc import Callable
from typing import Protocol


class BandwidthEstimator(Protocol):
    name: str

    def update(self, sample: float, now: float) -> None: ...

    def estimate(self, now: float) -> float: ...


def _check(sample: float, what: str = "a bandwidth sample") -> float:
    """``sample`` as a float if it is a real number, finite and >= 0; ``ValueError`` if not."""
    if not isinstance(sample, numbers.Real) or isinstance(sample, bool):
        raise ValueError(f"{what} must be a real number, got a {type(sample).__name__}")
    s = float(sample)
    if not (math.isfinite(s) and s >= 0):
        raise ValueError(f"{what} must be finite and >= 0 (Mbit/s), got {s!r}")
    return s


def _check_time(now: float, name: str) -> float:
    if not isinstance(now, numbers.Real) or isinstance(now, bool) or not math.isfinite(now):
        raise ValueError(f"{name}: the time of a sample must be a finite number, got {now!r:.40}")
    return float(now)


def _check_update(sample: float, now: float, name: str) -> float:
    _check_time(now, name)
    return _check(sample, f"{name}: a bandwidth sample")


class Oracle:
    """The true bandwidth at ``now``, from ``truth(now)``; samples are ignored."""

    name = "oracle"

    def __init__(self, truth: Callable[[float], float]) -> None:
        self._truth = truth

    def update(self, sample: float, now: float) -> None:
        _check_update(sample, now, self.name)

    def estimate(self, now: float) -> float:
        return float(self._truth(now))


class LastSample:
    name = "last"

    def __init__(self, prior: float = 0.0) -> None:
        self._value = _check(prior, "a prior")

    def update(self, sample: float, now: float) -> None:
        self._value = _check_update(sample, now, self.name)

    def estimate(self, now: float) -> float:
        return self._value


class Ewma:
    """``est += (1 - 2**(-dt / half_life)) * (sample - est)``; the first sample sets it."""

    name = "ewma"

    def __init__(self, half_life_s: float = 2.0, prior: float = 0.0) -> None:
        if not half_life_s > 0:
            raise ValueError(f"half-life must be positive, got {half_life_s}")
        self.half_life_s = half_life_s
        self._value = _check(prior, "a prior")
        self._last: float | None = None

    def update(self, sample: float, now: float) -> None:
        s = _check_update(sample, now, self.name)
        if self._last is None:
            self._value = s
        else:
            dt = max(0.0, now - self._last)
            w = 1.0 - 2.0 ** (-dt / self.half_life_s) if dt > 0 else 0.5
            self._value += w * (s - self._value)
        self._last = now

    def estimate(self, now: float) -> float:
        return self._value


class HarmonicMean:
    name = "harmonic"

    def __init__(self, k: int = 5, prior: float = 0.0) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self._window: deque[float] = deque(maxlen=k)
        self._prior = _check(prior, "a prior")

    def update(self, sample: float, now: float) -> None:
        self._window.append(_check_update(sample, now, self.name))

    def estimate(self, now: float) -> float:
        w = self._window
        if not w:
            return self._prior
        if min(w) == 0.0:
            return 0.0
        try:
            return len(w) / math.fsum(1.0 / s for s in w)
        except (OverflowError, ZeroDivisionError):  # inverses beyond float: samples near 0
            return 0.0


class Conservative:
    """The ``quantile`` (0..1) of the last ``window`` samples, linearly interpolated."""

    name = "conservative"

    def __init__(self, window: int = 10, quantile: float = 0.2, prior: float = 0.0) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not 0.0 <= quantile <= 1.0:
            raise ValueError(f"quantile must be in [0, 1], got {quantile}")
        self._window: deque[float] = deque(maxlen=window)
        self.quantile = quantile
        self._prior = _check(prior, "a prior")

    def update(self, sample: float, now: float) -> None:
        self._window.append(_check_update(sample, now, self.name))

    def estimate(self, now: float) -> float:
        if not self._window:
            return self._prior
        s = sorted(self._window)
        pos = self.quantile * (len(s) - 1)
        lo = int(pos)
        hi = min(lo + 1, len(s) - 1)
        return s[lo] + (s[hi] - s[lo]) * (pos - lo)


ESTIMATORS = ("oracle", "last", "ewma", "harmonic", "conservative")


def make_estimator(
    name: str, truth: Callable[[float], float] | None = None, **params: float
) -> BandwidthEstimator:
    """An estimator by name; ``truth`` is required for ``oracle``."""
    if name == "oracle":
        if truth is None:
            raise ValueError("the oracle estimator needs the true bandwidth (a trace)")
        return Oracle(truth)
    classes: dict[str, Callable[..., BandwidthEstimator]] = {
        "last": LastSample,
        "ewma": Ewma,
        "harmonic": HarmonicMean,
        "conservative": Conservative,
    }
    if name not in classes:
        raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}")
    try:
        return classes[name](**params)
    except TypeError as exc:
        raise ValueError(f"estimator {name!r}: {exc}") from None
