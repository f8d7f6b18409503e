"""``bevsplit bench compare``: how closely the simulation tracks live runs (the agreement targets).

For each live seed it runs ``bevsplit demo`` (``--engine emulated --profile paper``: the paper's
regime, or ``--engine torch``: the README demo, nano, shipped profile) for ``duration`` seconds,
then :func:`bevsplit.compare.compare_run` with ``sim_seeds`` simulated seeds, and reports per run:
the violation rate live and simulated and their difference in percentage points, the largest
difference of a selection share, the live and simulated per-frame prediction error of the e2e
latency, and whether the run meets the targets (emulated: violation rate within 2 points and every
share within 10; torch: violation rate within 5 points; emulated: live prediction error under
10 %). ``runs`` takes existing run folders instead (no live run: the smoke test and re-analysis).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bevsplit.benchmarks.report import emit
from bevsplit.compare import compare_run
from bevsplit.demo import demo_settings, run_demo

#: Agreement targets, percentage points (the issue's).
TARGETS = {
    "emulated": {"violation_pp": 2.0, "share_pp": 10.0, "prediction_error": 0.10},
    "torch": {"violation_pp": 5.0, "share_pp": None, "prediction_error": None},
}


def live_run(engine: str, seed: int, duration_s: float, out: Path) -> Path:
    """One demo run: the paper's regime for the emulated engine, the README demo for torch."""
    profile = "paper" if engine == "emulated" else None
    s = demo_settings(profile=profile, engine=engine, duration_s=duration_s, seed=seed, out=out)
    run_demo(s, say=lambda *_: None)
    return out


def row(result: dict[str, Any]) -> dict[str, Any]:
    """One run's agreement figures, and whether they meet the engine's targets."""
    live, sim, diff = result["live"], result["simulated"], result["difference"]
    target = TARGETS.get(result["engine"], TARGETS["torch"])
    vr_pp = 100 * diff["violation_rate"] if diff.get("violation_rate") is not None else None
    share_pp = 100 * max((abs(v) for v in diff["selection"].values()), default=0.0)
    ok = vr_pp is not None and abs(vr_pp) <= target["violation_pp"]
    if target["share_pp"] is not None:
        ok = ok and share_pp <= target["share_pp"]
    if target["prediction_error"] is not None:
        pe = live.get("prediction_error_rel")
        ok = ok and pe is not None and pe < target["prediction_error"]
    return {
        "run": Path(result["run"]).name,
        "engine": result["engine"],
        "frames": live["frames"],
        "live_violation_rate": live["violation_rate"],
        "sim_violation_rate": sim["violation_rate"],
        "violation_diff_pp": vr_pp,
        "max_share_diff_pp": share_pp,
        "live_prediction_error": live.get("prediction_error_rel"),
        "sim_prediction_error": sim.get("prediction_error_rel"),
        "overhead_live_ms": result["overhead_ms"].get("live"),
        "overhead_added_ms": result["overhead_ms"]["added_to_downlink_delay"],
        "load_average_1m": (result.get("load_average") or [None])[0],
        "lost_in_host_up": (result.get("live_datagrams") or {}).get("lost_in_host_up"),
        "meets_targets": ok,
    }


def run(
    *,
    engine: str = "emulated",
    live_seeds: Sequence[int] = (0, 1, 2),
    duration_s: float = 120.0,
    sim_seeds: int = 3,
    out: Path = Path("runs/bench-compare"),
    runs: Sequence[Path] = (),
    json_out: Path | None = None,
) -> list[dict[str, Any]]:
    folders = list(runs) or [
        live_run(engine, seed, duration_s, out / f"{engine}-{seed}") for seed in live_seeds
    ]
    results = [compare_run(f, seeds=sim_seeds) for f in folders]
    rows = [row(r) for r in results]
    extra = {"targets": TARGETS, "sim_seeds": sim_seeds, "comparisons": results}
    emit("live vs simulated (bevsplit compare)", rows, json_out, extra=extra)
    return rows
