"""The paper's trace-based evaluation (Section 5), in virtual time.

For every (lat_max, budget) cell the evaluation steps through a trace, the available uplink bandwidth
being ``budget x trace``. At each step the ``dynamic`` policy asks an estimator for the bandwidth and
calls optPar; each ``static:KEY`` policy always uses one configuration; ``static-min-violations`` is
the static configuration with the fewest violations in that cell (ties: lower mean latency, then the
profile's ranking). A violation is a step whose actual latency (Equation 4 with the true bandwidth)
exceeds lat_max. Two accuracies per policy: ``mean_accuracy`` (the paper's measure: each step
scores the profile's accuracy of the configuration chosen, whatever the latency) and
``accuracy_in_time`` (:mod:`common.adaptation.in_time`: a step that meets lat_max scores its
configuration's accuracy, a late one its rule's fallback, by default 0, as this project's vehicle
keeps no onboard result for a frame it sent).

Decisions happen once per trace sample by default, or at ``rate_hz`` with the trace held between its
samples. The estimator sees, after each step, the bandwidth that was available during it (what the
frame's fragment train would have measured).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from common.adaptation.bandwidth import BandwidthEstimator, make_estimator
from common.adaptation.in_time import ZERO_RULE, InTimeRule, in_time_scores
from common.adaptation.keys import ConfigKey
from common.adaptation.latency import LatencyTable
from common.adaptation.optimizer import opt_par_many, rank
from common.adaptation.profile import ConfigProfile, Profile
from common.adaptation.traces import Trace

DEFAULT_LAT_MAX_MS: tuple[float, ...] = tuple(float(v) for v in range(50, 251, 10))
DEFAULT_BUDGETS: tuple[float, ...] = tuple(round(0.05 * k, 2) for k in range(1, 21))
DYNAMIC = "dynamic"
MIN_VIOLATIONS = "static-min-violations"


def static_name(key: ConfigKey | str) -> str:
    """The policy that always runs ``key``: ``static:split=S,fpQ``."""
    return f"static:{key}"


@dataclass(frozen=True)
class CellResult:
    """One policy in one (lat_max, budget) cell.

    ``mean_accuracy`` is the mean, over the steps, of the profile's accuracy of the configuration
    run, in the profile's metric (``EvaluationResult.profile.accuracy_metric``: NDS, or a named
    proxy): the paper's measure. ``accuracy_in_time`` is the mean of what arrives within lat_max
    (a late step scores the evaluation's :class:`~common.adaptation.in_time.InTimeRule`: 0, or
    the fallback's accuracy). ``selection`` and ``config`` name configurations by their key's
    string.
    """

    lat_max_ms: float
    budget: float
    policy: str
    mean_accuracy: float
    accuracy_in_time: float
    violations: int
    violation_rate: float
    mean_latency_ms: float | None  # None when some step never completes (dead link)
    p95_latency_ms: float | None
    selection: dict[str, float]
    config: str | None = None  # for static-min-violations: which configuration it was

    @property
    def mean_nds(self) -> float:
        """Deprecated alias of :attr:`mean_accuracy` (NDS only when the profile's metric is NDS);
        kept for one release."""
        return self.mean_accuracy

    def as_row(self) -> dict[str, Any]:
        row = {
            "lat_max_ms": self.lat_max_ms,
            "budget": self.budget,
            "policy": self.policy,
            "mean_accuracy": self.mean_accuracy,
            "mean_nds": self.mean_accuracy,  # deprecated alias of mean_accuracy, for one release
            "accuracy_in_time": self.accuracy_in_time,
            "violations": self.violations,
            "violation_rate": self.violation_rate,
            "mean_latency_ms": self.mean_latency_ms,
            "p95_latency_ms": self.p95_latency_ms,
            "selection": self.selection,
        }
        if self.config is not None:
            row["config"] = self.config
        return row


@dataclass
class EvaluationResult:
    trace: Trace
    profile: Profile
    estimator: str
    lat_max_ms: tuple[float, ...]
    budgets: tuple[float, ...]
    steps: int
    rate_hz: float | None
    p_array: list[ConfigProfile]
    down_mbps: float | None = None
    in_time_rule: InTimeRule = ZERO_RULE
    rows: list[CellResult] = field(default_factory=list)
    _index: dict[tuple[float, float, str], CellResult] = field(default_factory=dict, repr=False)

    def row(self, lat_max_ms: float, budget: float, policy: str) -> CellResult:
        if len(self._index) != len(self.rows):
            self._index = {_cell_key(r.lat_max_ms, r.budget, r.policy): r for r in self.rows}
        try:
            return self._index[_cell_key(lat_max_ms, budget, policy)]
        except KeyError:
            raise KeyError(
                f"no row for lat_max={lat_max_ms}, budget={budget}, policy={policy}"
            ) from None

    def summary(self) -> dict[str, Any]:
        trace_info: dict[str, Any] = {"name": self.trace.name, **self.trace.stats()}
        trace_info.update(
            {k: v for k, v in self.trace.meta.items() if isinstance(v, (str, int, float))}
        )
        return {
            "trace": trace_info,
            "profile": self.profile.name,
            "accuracy_metric": self.profile.accuracy_metric.name,
            "accuracy_in_time_rule": self.in_time_rule.as_dict(),
            "profile_source": self.profile.source.description,
            "estimator": self.estimator,
            "decisions": {"steps": self.steps, "rate_hz": self.rate_hz},
            "downlink_mbps": self.down_mbps,
            "lat_max_ms": list(self.lat_max_ms),
            "budgets": list(self.budgets),
            "p_array": [str(c.key) for c in self.p_array],
            "rows": [r.as_row() for r in self.rows],
        }


def _cell_key(lat_max_ms: float, budget: float, policy: str) -> tuple[float, float, str]:
    return (round(float(lat_max_ms), 6), round(float(budget), 6), policy)


def decision_times(trace: Trace, rate_hz: float | None) -> np.ndarray:
    """One decision per trace sample, or every ``1/rate_hz`` seconds over the trace's duration."""
    if rate_hz is None:
        return trace.times_s - trace.times_s[0]
    if not rate_hz > 0:
        raise ValueError(f"perception rate must be positive, got {rate_hz}")
    n = int(np.floor(trace.duration_s * rate_hz + 1e-9))
    return np.arange(max(n, 1)) / rate_hz


def estimate_series(
    estimator: BandwidthEstimator, times: np.ndarray, available: np.ndarray
) -> np.ndarray:
    """The estimator's answer before each step, fed the available bandwidth after each step."""
    out = np.empty(len(times))
    for i, (t, bw) in enumerate(zip(times.tolist(), available.tolist(), strict=True)):
        out[i] = estimator.estimate(t)
        estimator.update(bw, t)
    return out


EstimatorFactory = Callable[[Callable[[float], float]], BandwidthEstimator]


def estimator_factory(name: str, **params: float) -> EstimatorFactory:
    """A factory giving a fresh estimator per cell; ``truth`` feeds the oracle."""
    make_estimator(name, truth=lambda t: 0.0, **params)  # validate the name and parameters now
    return lambda truth: make_estimator(name, truth=truth, **params)


def evaluate(
    trace: Trace,
    profile: Profile,
    lat_max_ms: Sequence[float] = DEFAULT_LAT_MAX_MS,
    budgets: Sequence[float] = DEFAULT_BUDGETS,
    estimator: str = "oracle",
    estimator_params: dict[str, float] | None = None,
    rate_hz: float | None = None,
    progress: Callable[[Iterable[float]], Iterable[float]] | None = None,
    down_mbps: float | None = None,
    late_fallback: str | None = None,
) -> EvaluationResult:
    """Score ``dynamic``, every ``static:KEY`` and ``static-min-violations`` on every cell.

    ``down_mbps``: a fixed downlink bandwidth; configurations that declare a downlink payload (the
    CPM size of measured profiles) then take payload / bandwidth instead of their measured C2V time.
    ``late_fallback``: a configuration of the profile (e.g. ``onboard,fp16``, enabled or not) whose
    result a late step scores in ``accuracy_in_time`` when the fallback itself meets lat_max at
    that step; by default a late step scores 0.
    """
    lat_max = tuple(float(v) for v in lat_max_ms)
    budget_list = tuple(float(b) for b in budgets)
    if not lat_max or not budget_list:
        raise ValueError("the grid needs at least one lat_max and one budget")
    if any(not v > 0 for v in lat_max):
        raise ValueError(f"lat_max values must be positive, got {lat_max}")
    if any(not (b >= 0 and np.isfinite(b)) for b in budget_list):
        raise ValueError(f"budgets must be finite and >= 0, got {budget_list}")
    if down_mbps is not None and not (down_mbps >= 0 and np.isfinite(down_mbps)):
        raise ValueError(f"the downlink bandwidth must be finite and >= 0, got {down_mbps}")
    factory = estimator_factory(estimator, **(estimator_params or {}))
    fallback = _fallback_config(profile, late_fallback)
    rule = (
        ZERO_RULE if fallback is None else InTimeRule(str(fallback.key), float(fallback.accuracy))
    )
    fb_table = None if fallback is None else LatencyTable.from_configs([fallback])

    p_array = rank(profile.active())
    table = LatencyTable.from_configs(p_array)
    keys = [str(c.key) for c in p_array]
    accuracy = table.accuracy
    times = decision_times(trace, rate_hz)
    base_bw = np.asarray(trace.rate_at(times), dtype=np.float64)
    lm = np.asarray(lat_max)
    bw_down = None if down_mbps is None else np.full(len(times), float(down_mbps))

    result = EvaluationResult(
        trace=trace,
        profile=profile,
        estimator=estimator,
        lat_max_ms=lat_max,
        budgets=budget_list,
        steps=len(times),
        rate_hz=rate_hz,
        p_array=p_array,
        down_mbps=down_mbps,
        in_time_rule=rule,
    )
    iterator: Iterable[float] = progress(budget_list) if progress else budget_list
    n_steps = len(times)
    for budget in iterator:
        available = budget * base_bw
        est = estimate_series(
            factory(lambda t, b=budget: b * float(trace.rate_at(t))), times, available
        )
        true_lat = table.totals(available, bw_down)  # (steps, n)
        choice = opt_par_many(table, est, bw_down, lm)  # (L, steps)
        chosen_lat = np.take_along_axis(true_lat[None, :, :], choice[:, :, None], axis=2)[..., 0]
        dyn_viol = (chosen_lat > lm[:, None]).sum(axis=1)
        static_viol = (true_lat[None, :, :] > lm[:, None, None]).sum(axis=1)  # (L, n)
        static_mean = _mean_or_inf(true_lat, axis=0)  # (n,)
        static_p95 = _p95(true_lat, axis=0)
        fb_lat = None if fb_table is None else fb_table.totals(available, bw_down)[:, 0]
        for li, lmax in enumerate(lat_max):
            counts = np.bincount(choice[li], minlength=len(keys))
            fb_ok = None if fb_lat is None else fb_lat <= lmax
            dyn_in_time = in_time_scores(accuracy[choice[li]], chosen_lat[li] <= lmax, rule, fb_ok)
            static_in_time = [
                float(in_time_scores(
                    np.full(n_steps, accuracy[j]), true_lat[:, j] <= lmax, rule, fb_ok
                ).mean())
                for j in range(len(keys))
            ]  # fmt: skip
            result.rows.append(
                CellResult(
                    lat_max_ms=lmax,
                    budget=budget,
                    policy=DYNAMIC,
                    mean_accuracy=float(accuracy[choice[li]].mean()),
                    accuracy_in_time=float(dyn_in_time.mean()),
                    violations=int(dyn_viol[li]),
                    violation_rate=float(dyn_viol[li]) / n_steps,
                    mean_latency_ms=_finite(_mean_or_inf(chosen_lat[li], axis=0)),
                    p95_latency_ms=_finite(_p95(chosen_lat[li], axis=0)),
                    selection={k: float(c) / n_steps for k, c in zip(keys, counts, strict=True)},
                )
            )
            result.rows.extend(
                _static_rows(
                    lmax,
                    budget,
                    keys,
                    accuracy,
                    static_in_time,
                    static_viol[li],
                    static_mean,
                    static_p95,
                    n_steps,
                )
            )
    return result


def _static_rows(
    lmax: float,
    budget: float,
    keys: list[str],
    accuracy: np.ndarray,
    in_time: list[float],
    viol: np.ndarray,
    mean: np.ndarray,
    p95: np.ndarray,
    n_steps: int,
) -> list[CellResult]:
    """One row per static configuration, then ``static-min-violations``."""
    rows = [
        CellResult(
            lat_max_ms=lmax,
            budget=budget,
            policy=static_name(key),
            mean_accuracy=float(accuracy[j]),
            accuracy_in_time=in_time[j],
            violations=int(viol[j]),
            violation_rate=float(viol[j]) / n_steps,
            mean_latency_ms=_finite(mean[j]),
            p95_latency_ms=_finite(p95[j]),
            selection={key: 1.0},
        )
        for j, key in enumerate(keys)
    ]
    # Fewest violations; ties: lower mean latency, then the p_array order.
    best = int(np.lexsort((np.arange(len(keys)), mean, viol))[0])
    rows.append(replace(rows[best], policy=MIN_VIOLATIONS, config=keys[best]))
    return rows


def _fallback_config(profile: Profile, key: str | None) -> ConfigProfile | None:
    """The profile's configuration ``key`` (enabled or not), for the late-step fallback."""
    if key is None:
        return None
    want = ConfigKey.parse(key)
    for c in profile.configs:
        if c.key == want:
            return c
    have = ", ".join(str(c.key) for c in profile.configs)
    raise ValueError(f"late fallback {key[:40]!r} is not in profile {profile.name} ({have})")


def _mean_or_inf(a: np.ndarray, axis: int) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.mean(a, axis=axis)


def _p95(a: np.ndarray, axis: int) -> np.ndarray:
    return np.percentile(a, 95, axis=axis, method="higher")


def _finite(v: float | np.ndarray) -> float | None:
    x = float(v)
    return x if np.isfinite(x) else None


#: The paper's two static baselines, (split=1, fp32) and (split=5, fp8).
PAPER_HIGH = ConfigKey.hybrid(1, "fp32")
PAPER_LOW = ConfigKey.hybrid(5, "fp8")


def nearest(values: tuple[float, ...], target: float) -> float:
    """The value of ``values`` nearest ``target`` (the grid point a table or figure shows)."""
    return min(values, key=lambda v: abs(v - target))


def reference_configs(result: EvaluationResult) -> tuple[str, str]:
    """The paper's two static baselines when present, else the most and least accurate ones
    (the keys' strings, as in the policy names)."""
    keys = [c.key for c in result.p_array]
    hi = PAPER_HIGH if PAPER_HIGH in keys else keys[0]
    lo = PAPER_LOW if PAPER_LOW in keys else keys[-1]
    return str(hi), str(lo)
