"""The link's latency statistics (:class:`link.relay.LatencyStats`): percentiles of a window of
recent samples from a log-spaced histogram, within one bin (1 %) of the exact ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from link.relay import LATENCY_BIN_RATIO, LATENCY_FLOOR_S, LatencyStats


def _exact(values: np.ndarray, q: float) -> float:
    """The nearest-rank percentile, ms."""
    a = np.sort(values)
    return float(a[max(0, math.ceil(q / 100 * len(a)) - 1)]) * 1e3


def test_percentiles_are_within_one_bin_of_the_exact_ones():
    x = np.random.default_rng(1).lognormal(math.log(0.005), 0.8, 20_000)
    s = LatencyStats(keep=50_000)
    for v in x:
        s.add(float(v))
    d = s.as_dict()
    assert d["count"] == 20_000
    assert d["mean_ms"] == pytest.approx(x.mean() * 1e3)
    assert d["max_ms"] == pytest.approx(x.max() * 1e3)
    for q, key in ((50, "p50_ms"), (95, "p95_ms")):
        assert d[key] == pytest.approx(_exact(x, q), rel=LATENCY_BIN_RATIO - 1)
    for q in (1, 10, 99, 100):
        assert s.percentile_ms(q) == pytest.approx(_exact(x, q), rel=LATENCY_BIN_RATIO - 1)


def test_the_window_holds_only_the_recent_samples():
    s = LatencyStats(keep=1000)
    for _ in range(5000):
        s.add(0.001)
    for _ in range(1000):
        s.add(0.020)
    # the percentiles see the last 1000 (20 ms); count, mean and max every sample
    assert s.as_dict()["p50_ms"] == pytest.approx(20.0, rel=0.01)
    assert s.percentile_ms(0) == pytest.approx(20.0, rel=0.01)
    assert s.count == 6000 and s.as_dict()["mean_ms"] == pytest.approx((5 + 20) / 6)
    for _ in range(600):
        s.add(0.001)
    assert s.as_dict()["p50_ms"] == pytest.approx(1.0, rel=0.01)  # 600 of the last 1000


def test_out_of_range_samples_land_in_the_end_bins():
    s = LatencyStats()
    for v in (0.0, -1.0, LATENCY_FLOOR_S / 2):
        s.add(v)
    assert s.percentile_ms(100) == pytest.approx(LATENCY_FLOOR_S * 1e3)
    s.add(1e9)  # beyond the last bin: clamped there, not an error
    assert s.percentile_ms(100) > 0.9e8
    assert LatencyStats().as_dict() == {"count": 0}
