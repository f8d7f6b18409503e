"""Percentile clipping: exact thresholds, the sampled estimate and its stated rank-error bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.codec.clipping import (
    ClipConfig,
    ClipError,
    clip,
    clip_thresholds,
    estimate_thresholds,
    exact_thresholds,
    rank_error_bound,
)


def _distributions(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    normal = rng.standard_normal(n).astype(np.float32)
    return {
        "normal": normal,
        "relu": np.maximum(normal, 0),  # a third of the mass is a tie at 0, like ReLU outputs
        "heavy_tail": rng.standard_cauchy(n).astype(np.float32),
        "discrete": rng.integers(0, 5, n).astype(np.float32),
        "sorted": np.sort(normal),  # structure along the memory order must not bias the sample
    }


def test_exact_matches_numpy_percentiles():
    x = np.random.default_rng(0).standard_normal((3, 50, 7)).astype(np.float32)
    th = exact_thresholds(x, 10, 90)
    lo, hi = np.percentile(x.reshape(-1), [10, 90])
    assert (th.low, th.high, th.method) == (pytest.approx(lo), pytest.approx(hi), "exact")


def test_rank_error_bound_formula():
    assert rank_error_bound(1 << 20, 1e-6) == pytest.approx(
        100 * math.sqrt(math.log(2e6) / (2 * (1 << 20)))
    )
    assert rank_error_bound(1 << 20, 1e-6) < 0.27
    assert rank_error_bound(1 << 18, 1e-6) == pytest.approx(2 * rank_error_bound(1 << 20, 1e-6))


@pytest.mark.parametrize("name", ["normal", "relu", "heavy_tail", "discrete", "sorted"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_estimate_stays_within_its_rank_bound(name, seed):
    x = _distributions(1_000_000)[name]
    m = 1 << 14
    eps = rank_error_bound(m, 1e-6)  # about 2.1 percentile points for this small sample
    est = estimate_thresholds(x, 10, 90, sample_size=m, seed=seed)
    assert est.method == "estimate"
    for p, v in ((10, est.low), (90, est.high)):
        lo_bound, hi_bound = np.percentile(x, [max(p - eps, 0), min(p + eps, 100)])
        assert lo_bound <= v <= hi_bound, (name, p, v, lo_bound, hi_bound)


def test_bound_is_not_vacuous():
    """On a continuous distribution the bound's band is narrow: far-off thresholds fail it."""
    x = _distributions(1_000_000)["normal"]
    eps = rank_error_bound(1 << 14, 1e-6)
    lo_bound, hi_bound = np.percentile(x, [10 - eps, 10 + eps])
    assert hi_bound - lo_bound < 0.3  # in units of the standard deviation
    assert not lo_bound <= np.percentile(x, 20) <= hi_bound


def test_clip_thresholds_picks_the_method_by_size():
    cfg = ClipConfig(sample_size=1 << 12, exact_max_elements=1 << 14)
    small = np.arange(1 << 14, dtype=np.float32)
    large = np.arange(1 << 16, dtype=np.float32)
    assert clip_thresholds(small, cfg).method == "exact"
    th = clip_thresholds(large, cfg)
    assert th.method == "estimate"
    eps = rank_error_bound(cfg.sample_size, cfg.delta)
    assert np.percentile(large, 10 - eps) <= th.low <= np.percentile(large, 10 + eps)
    # Deterministic: the same seed gives the same thresholds.
    assert clip_thresholds(large, cfg) == th


def test_clip_limits_values_and_keeps_inner_ones():
    x = np.linspace(-5, 5, 101, dtype=np.float32)
    th = exact_thresholds(x, 10, 90)
    y = clip(x, th)
    assert y.dtype == np.float32
    assert y.min() == pytest.approx(th.low) and y.max() == pytest.approx(th.high)
    inner = (x > th.low) & (x < th.high)
    assert np.array_equal(y[inner], x[inner])


def test_constant_and_zero_tensors():
    for value in (0.0, 3.5):
        th = exact_thresholds(np.full((4, 4), value, np.float32), 10, 90)
        assert th.low == th.high == value


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_is_refused(bad):
    x = np.ones(100, np.float32)
    x[7] = bad
    with pytest.raises(ClipError, match="NaN or infinite"):
        exact_thresholds(x, 10, 90)
    with pytest.raises(ClipError, match="NaN or infinite"):
        estimate_thresholds(np.full(100, bad, np.float32), 10, 90, sample_size=16)


def test_bad_configs_are_refused():
    with pytest.raises(ClipError, match="low <= high"):
        ClipConfig(low=90, high=10)
    with pytest.raises(ClipError, match="low <= high"):
        ClipConfig(low=-1, high=10)
    with pytest.raises(ClipError, match="sample_size"):
        ClipConfig(sample_size=0)
    with pytest.raises(ClipError, match="empty"):
        exact_thresholds(np.zeros(0, np.float32), 10, 90)


@settings(max_examples=60, deadline=None)
@given(
    x=hnp.arrays(
        np.float32,
        st.integers(1, 300),
        elements=st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32),
    ),
    low=st.floats(0, 100),
    span=st.floats(0, 100),
)
def test_property_clip_output_within_thresholds(x, low, span):
    high = min(low + span, 100.0)
    th = exact_thresholds(x, low, high)
    y = clip(x, th)
    assert th.low <= th.high
    assert np.all(y >= np.float32(th.low)) and np.all(y <= np.float32(th.high))
    # The thresholds lie within the data's range.
    assert x.min() <= th.low and th.high <= x.max()


def test_default_threshold_and_its_bound():
    """Defaults: exact up to 256 Ki elements, then a 64 Ki sample with a 1.05-point rank bound."""
    cfg = ClipConfig()
    assert (cfg.exact_max_elements, cfg.sample_size, cfg.delta) == (1 << 18, 1 << 16, 1e-6)
    eps = rank_error_bound(cfg.sample_size, cfg.delta)
    assert eps == pytest.approx(100 * math.sqrt(math.log(2e6) / (2 * (1 << 16))))
    assert 1.05 < eps < 1.06
    rng = np.random.default_rng(3)
    at = rng.standard_normal(1 << 18).astype(np.float32)
    assert clip_thresholds(at, cfg).method == "exact"
    above = np.maximum(rng.standard_normal((1 << 18) + 1).astype(np.float32), 0)
    for seed in range(3):
        th = clip_thresholds(above, ClipConfig(seed=seed))
        assert th.method == "estimate"
        for p, v in ((10, th.low), (90, th.high)):
            lo_bound, hi_bound = np.percentile(above, [max(p - eps, 0), min(p + eps, 100)])
            assert lo_bound <= v <= hi_bound, (seed, p, v, lo_bound, hi_bound)


@pytest.mark.parametrize("name", ["normal", "relu", "heavy_tail", "discrete", "sorted"])
def test_default_estimate_within_bound_on_a_split1_sized_tensor(name):
    """A ``nano`` split-1 feature has 2.75 Mi elements; here 3 Mi of each distribution."""
    x = _distributions(3 << 20)[name]
    cfg = ClipConfig()
    eps = rank_error_bound(cfg.sample_size, cfg.delta)
    th = clip_thresholds(x, cfg)
    assert th.method == "estimate"
    for p, v in ((10, th.low), (90, th.high)):
        lo_bound, hi_bound = np.percentile(x, [max(p - eps, 0), min(p + eps, 100)])
        assert lo_bound <= v <= hi_bound, (name, p, v, lo_bound, hi_bound)
