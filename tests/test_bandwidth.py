from __future__ import annotations

import pytest

from common.adaptation.bandwidth import (
    ESTIMATORS,
    Conservative,
    Ewma,
    HarmonicMean,
    LastSample,
    make_estimator,
)


def test_prior_before_any_sample():
    for name in ESTIMATORS[1:]:
        assert make_estimator(name).estimate(0.0) == 0.0
        assert make_estimator(name, prior=7.0).estimate(0.0) == 7.0


def test_oracle_reads_the_truth_at_now():
    est = make_estimator("oracle", truth=lambda t: 10.0 + t)
    est.update(99.0, 0.0)
    assert est.estimate(2.0) == 12.0
    with pytest.raises(ValueError, match="needs the true bandwidth"):
        make_estimator("oracle")


def test_last_sample():
    e = LastSample()
    e.update(5.0, 0.0)
    e.update(0.0, 1.0)  # a dead link is a valid sample
    assert e.estimate(1.0) == 0.0


def test_ewma_is_time_aware():
    e = Ewma(half_life_s=1.0)
    e.update(10.0, 0.0)
    assert e.estimate(0.0) == 10.0  # the first sample sets it
    e.update(20.0, 1.0)  # one half-life later: half way
    assert e.estimate(1.0) == pytest.approx(15.0)
    e.update(15.0, 11.0)
    e.update(0.0, 21.0)  # ten half-lives: almost all weight on the new sample
    assert e.estimate(21.0) == pytest.approx(15.0 * 2**-10, rel=1e-9)


def test_harmonic_mean_window():
    e = HarmonicMean(k=3)
    for i, s in enumerate([100.0, 10.0, 20.0, 40.0]):
        e.update(s, float(i))
    assert e.estimate(4.0) == pytest.approx(3 / (1 / 10 + 1 / 20 + 1 / 40))
    e.update(0.0, 5.0)
    assert e.estimate(5.0) == 0.0


def test_conservative_is_a_low_quantile():
    e = Conservative(window=5, quantile=0.25)
    for i, s in enumerate([50.0, 10.0, 30.0, 20.0, 40.0]):
        e.update(s, float(i))
    assert e.estimate(5.0) == pytest.approx(20.0)
    e.update(60.0, 5.0)  # 50 leaves the window: 10 20 30 40 60
    assert e.estimate(6.0) == pytest.approx(20.0)
    low = Conservative(window=3, quantile=0.0)
    for i, v in enumerate([7.0, 3.0, 9.0]):
        low.update(v, float(i))
    assert low.estimate(3.0) == 3.0  # quantile 0: the window's minimum


def test_bad_parameters_and_samples():
    with pytest.raises(ValueError, match="unknown estimator 'kalman'"):
        make_estimator("kalman")
    with pytest.raises(ValueError, match="estimator 'ewma'"):
        make_estimator("ewma", k=3)
    with pytest.raises(ValueError, match="half-life must be positive"):
        Ewma(half_life_s=0)
    with pytest.raises(ValueError, match="quantile"):
        Conservative(quantile=2)
    with pytest.raises(ValueError, match="finite and >= 0"):
        LastSample().update(-1.0, 0.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        HarmonicMean().update(float("nan"), 0.0)


@pytest.mark.parametrize("name", ESTIMATORS[1:])
@pytest.mark.parametrize(
    ("sample", "now", "text"),
    [
        (float("inf"), 0.0, "finite and >= 0"),
        (float("nan"), 0.0, "finite and >= 0"),
        (-1e-9, 0.0, "finite and >= 0"),
        ("5", 0.0, "real number, got a str"),
        (True, 0.0, "real number, got a bool"),
        (5.0, float("nan"), "time of a sample must be a finite number"),
        (5.0, float("inf"), "time of a sample must be a finite number"),
    ],
)
def test_update_refuses_bad_values_naming_the_estimator(name, sample, now, text):
    e = make_estimator(name, prior=3.0)
    with pytest.raises(ValueError, match=text) as info:
        e.update(sample, now)
    assert str(info.value).startswith(f"{name}:")
    assert e.estimate(1.0) == 3.0  # a refused sample changes nothing


def test_oracle_refuses_bad_samples_too():
    est = make_estimator("oracle", truth=lambda t: 1.0)
    with pytest.raises(ValueError, match="oracle: a bandwidth sample"):
        est.update(float("inf"), 0.0)


@pytest.mark.parametrize("name", ESTIMATORS[1:])
def test_extreme_finite_samples_never_raise(name):
    """Every finite sample >= 0 is valid: the smallest subnormal and the largest float as well.
    A harmonic mean over 5e-324 once overflowed (1/5e-324 is inf; fsum of big inverses raises)."""
    e = make_estimator(name)
    for i, s in enumerate([5e-324, 1e-308, 1e-308, 1.7e308, 1.7e308, 0.0, 5e-324, 1.0]):
        e.update(s, float(i))
        est = e.estimate(float(i))
        assert est >= 0.0 and est == est  # neither negative nor NaN


def test_harmonic_mean_of_samples_near_zero_is_zero():
    e = HarmonicMean(k=3)
    for i, s in enumerate([1e-308, 1e-308, 1e-308]):
        e.update(s, float(i))
    assert e.estimate(3.0) == 0.0
    e = HarmonicMean(k=2)
    e.update(5e-324, 0.0)
    e.update(100.0, 1.0)
    assert e.estimate(1.0) == 0.0  # 2 / (inf + 0.01)
