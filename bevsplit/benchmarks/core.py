"""Benchmark of the decision core: one optPar call, and the whole default evaluation grid.

Targets (issue 2): one ``opt_par`` call under 20 us; the default grid (21 lat_max x 20 budgets) over a
654-sample trace with all policies under 2 s.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from bevsplit.benchmarks.report import emit
from common.adaptation.evaluation import DEFAULT_BUDGETS, DEFAULT_LAT_MAX_MS, evaluate
from common.adaptation.optimizer import opt_par, rank
from common.adaptation.profile import load_profile
from common.adaptation.traces import synth_trace


def _per_call_us(fn, args_list, rounds: int = 7) -> tuple[float, float]:
    """Median and best (over rounds) mean time per call, microseconds."""
    per = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for args in args_list:
            fn(*args)
        per.append((time.perf_counter() - t0) / len(args_list) * 1e6)
    return statistics.median(per), min(per)


def run(json_out: Path | None = None, repeats: int = 5) -> list[dict]:
    profile = load_profile("paper")
    p_array = rank(profile.active())
    trace = synth_trace()
    rng = np.random.default_rng(0)
    bws = rng.uniform(0, 60, 10_000).tolist()
    rows: list[dict] = []

    cases = {
        "opt_par, random bandwidth 0-60 Mbit/s, lat_max 100 ms": [
            (p_array, b, None, 100.0) for b in bws
        ],
        f"opt_par, worst case (no configuration fits: scans all {len(p_array)})": [
            (p_array, b, None, 1.0) for b in bws
        ],
        "opt_par, best case (first configuration fits)": [(p_array, 1e4, None, 1e4)] * 10_000,
    }
    for name, args in cases.items():
        med, best = _per_call_us(opt_par, args)
        rows.append(
            {"benchmark": name, "median": med, "best": best, "unit": "us/call", "target": "< 20"}
        )

    policies = len(p_array) + 2  # dynamic, static-min-violations and one static per configuration
    for estimator in ("oracle", "harmonic"):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            evaluate(trace, profile, DEFAULT_LAT_MAX_MS, DEFAULT_BUDGETS, estimator=estimator)
            times.append(time.perf_counter() - t0)
        cells = len(DEFAULT_LAT_MAX_MS) * len(DEFAULT_BUDGETS)
        rows.append(
            {
                "benchmark": f"default grid ({cells} cells x {len(trace)} steps x {policies} "
                f"policies), {estimator}",
                "median": statistics.median(times),
                "best": min(times),
                "unit": "s",
                "target": "< 2",
            }
        )
    emit("decision core (issue 2)", rows, json_out)
    return rows
