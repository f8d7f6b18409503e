"""Percentile clipping of feature tensors (the paper's Algorithm 2, ``percLoc``, lines 3-5).

Values below the ``low`` percentile and above the ``high`` percentile of a tensor are set to those
thresholds (the paper's default is the 10th and 90th percentile, per tensor).

Two ways to find the thresholds:

- :func:`exact_thresholds`: the exact percentiles of all elements (linear interpolation between order
  statistics, numpy's default definition). It runs a selection over the whole tensor, about a second
  per 100 million elements on one core.
- :func:`estimate_thresholds`: the same percentiles of a seeded uniform random sample (with
  replacement) of ``m`` elements. **Error bound** (the Dvoretzky-Kiefer-Wolfowitz inequality, with
  Massart's constant): with probability at least ``1 - delta`` the empirical CDF of the sample is
  within ``eps = sqrt(ln(2 / delta) / (2 m))`` of the tensor's CDF everywhere, so the estimated
  ``p``-th percentile lies between the tensor's exact ``(p - 100 eps)``-th and ``(p + 100 eps)``-th
  percentiles. It is a bound on the *rank* (which fraction of the tensor falls below the threshold),
  not on the value. :func:`rank_error_bound` returns ``100 eps`` in percentile points; the defaults
  (``m = 2**16``, ``delta = 1e-6``) give 1.05 percentile points: the estimated 10th percentile lies
  between the exact 8.95th and 11.05th (and 2**20 would give 0.26). Both percentiles come from one
  partition of the sample (about 2.5 ms for 2**16 elements on one core).

:func:`clip_thresholds` picks the method: the estimate when the tensor has more than
``ClipConfig.exact_max_elements`` elements (default 2**18 = 256 Ki, so the sample is at most a
quarter of the tensor), the exact percentiles otherwise (about 1.5 ms per 100 Ki elements). A
``nano`` split-1 feature (2.75 Mi elements) costs about 2.5 ms instead of about 30 ms exact. Non-finite values (NaN, +-inf) are rejected with :class:`ClipError`: a
percentile of a tensor holding NaN is meaningless, and the codec refuses such features anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class ClipError(ValueError):
    """Clipping was asked for something impossible (bad percentiles, non-finite or empty tensor)."""


@dataclass(frozen=True)
class ClipConfig:
    """Which percentiles to clip at and how to find them.

    ``low``/``high`` are percentiles in [0, 100] with ``low <= high``. ``sample_size`` and ``delta``
    set the estimate's error bound (see the module docstring); tensors with at most
    ``exact_max_elements`` elements always get exact percentiles.
    """

    low: float = 10.0
    high: float = 90.0
    sample_size: int = 1 << 16
    delta: float = 1e-6
    exact_max_elements: int = 1 << 18
    seed: int = 0

    def __post_init__(self) -> None:
        if not (0.0 <= self.low <= self.high <= 100.0):
            raise ClipError(
                f"clip percentiles must satisfy 0 <= low <= high <= 100, got ({self.low}, {self.high})"
            )
        if self.sample_size < 1:
            raise ClipError(f"sample_size must be >= 1, got {self.sample_size}")
        if not (0.0 < self.delta < 1.0):
            raise ClipError(f"delta must be in (0, 1), got {self.delta}")
        if self.exact_max_elements < 0:
            raise ClipError(f"exact_max_elements must be >= 0, got {self.exact_max_elements}")


@dataclass(frozen=True)
class ClipThresholds:
    """The values a tensor was clipped to, and how they were found."""

    low: float
    high: float
    method: str  # "exact" or "estimate"


def rank_error_bound(sample_size: int, delta: float) -> float:
    """DKW bound in percentile points: the estimate's rank error exceeds it with prob. <= delta."""
    if sample_size < 1 or not (0.0 < delta < 1.0):
        raise ClipError(f"need sample_size >= 1 and 0 < delta < 1, got {sample_size}, {delta}")
    return 100.0 * math.sqrt(math.log(2.0 / delta) / (2.0 * sample_size))


def _flat_finite(x: np.ndarray) -> np.ndarray:
    flat = np.asarray(x).reshape(-1)
    if flat.size == 0:
        raise ClipError("cannot clip an empty tensor")
    if flat.dtype != np.float32:
        flat = flat.astype(np.float32)
    if not np.isfinite(flat).all():
        raise ClipError("tensor holds NaN or infinite values; refusing to clip it")
    return flat


def exact_thresholds(x: np.ndarray, low: float, high: float) -> ClipThresholds:
    """Exact ``low``/``high`` percentiles of all elements of ``x``."""
    flat = _flat_finite(x)
    lo, hi = np.percentile(flat, [low, high])
    return ClipThresholds(float(lo), float(hi), "exact")


def estimate_thresholds(
    x: np.ndarray, low: float, high: float, *, sample_size: int = 1 << 16, seed: int = 0
) -> ClipThresholds:
    """Percentiles of a seeded uniform sample (with replacement) of ``sample_size`` elements.

    Finiteness is checked on the sample only (a full check would cost what the sample saves); the
    codec checks the whole tensor after clipping.
    """
    flat = np.asarray(x).reshape(-1)
    if flat.size == 0:
        raise ClipError("cannot clip an empty tensor")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, flat.size, size=sample_size)
    sample = _flat_finite(flat[idx])
    lo, hi = np.percentile(sample, [low, high])
    return ClipThresholds(float(lo), float(hi), "estimate")


def clip_thresholds(x: np.ndarray, config: ClipConfig) -> ClipThresholds:
    """Thresholds for ``x``: exact for small tensors, the bounded estimate for large ones."""
    n = int(np.asarray(x).size)
    if n <= config.exact_max_elements or n <= config.sample_size:
        return exact_thresholds(x, config.low, config.high)
    return estimate_thresholds(
        x, config.low, config.high, sample_size=config.sample_size, seed=config.seed
    )


def clip(x: np.ndarray, thresholds: ClipThresholds, *, out: np.ndarray | None = None) -> np.ndarray:
    """``x`` with every value limited to ``[thresholds.low, thresholds.high]`` (float32)."""
    arr = np.asarray(x, dtype=np.float32)
    return np.clip(arr, np.float32(thresholds.low), np.float32(thresholds.high), out=out)
