"""``bevsplit compare RUN_DIR``: a live run against its twin in the simulator.

The run folder of a live run (``bevsplit demo``, or ``bevsplit vehicle run`` with ``--trace``)
records what a simulation of it needs: the vehicle's settings in ``summary.json`` (period, bound,
estimator, prior, mode, duration, budget, seed, profile, engine, the trace's path and the UNIX time
``trace_t0`` at which the link started it), the trace itself (``trace.csv``), and, from the demo,
the link's settings (``demo.json``: delays, loss, queue, downlink). The simulation replays the same
trace from the same **start offset** (the vehicle's first capture minus ``trace_t0``: the live link
had been running that long when the vehicle began) with the same settings and seed
(:func:`simulate_run`). With ``seeds`` > 1 it runs seeds ``seed, seed + 1, ...`` (the engine's
stage times and the links' randomness change; the trace and its offset do not), and the simulated
side is the **mean over the seeds** of each figure (each selection share, each per-configuration
mean; a figure a seed does not have, e.g. a configuration it never chose, is averaged over the seeds
that have it).

Which profile the simulated engine runs (``engine_profile``):

- an emulated live run: the run's own profile (the same tables the live engine drew from);
- a run on a model engine (torch, onnx, torch-compiled: the demo's ``auto`` runs the last two):
  ``measured`` (default), a profile made from the run's telemetry (:func:`measured_profile`): per
  configuration the mean and spread of every stage the live nodes timed, so the live machine's contention between the two nodes (the cloud's head slower while the
  vehicle computes) is in the simulated times; configurations the run never chose keep the
  profile's values. ``profile`` uses the run's profile as it is (the shipped one). Either way the
  simulated vehicle's controller starts from the run's profile, as the live one did.

Figures, for each side (:func:`metrics`): frames, ``violation_rate`` (frames violated or lost, over
frames; a lost frame is a violation too), lost frames, ``selection`` (configuration to share of
frames), mean accuracy (the profile's accuracy of each frame's configuration, averaged over frames),
latency p50/p95 (delivered frames), the estimator's error against the trace, the per-frame
prediction error of the end-to-end latency (``|e2e - predicted| / e2e``, mean over delivered
frames), and per configuration the mean e2e and its mean absolute prediction error.
``difference`` is simulated minus live, figure by figure. Beside it, the twin's own uncertainty
(:mod:`bevsplit.compare_spread`): ``simulated_spread``, each share's (and the violation rate's
and mean accuracy's) min, max and std over the seeds, and ``selection_target``, whether every
live share lies within the seeds' range widened by ``share_slack`` (or traded places with a
near-equal configuration).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table

from bevsplit.compare_model import (
    OVERHEAD_MODELS,
    apply_overhead,
    extra_delays,
    first_datagram_delays,
    round_trip_rests,
    send_gaps,
    uniform_model,
)
from bevsplit.compare_spread import SHARE_SLACK, seed_spread, selection_target
from bevsplit.demo import RUN_SETTINGS, DemoSettings, link_settings
from bevsplit.runner import InProcess, Runner
from bevsplit.simulation import Simulation
from bevsplit.simulation_settings import SimSettings
from common.adaptation.profile import Component, Profile, load_profile
from common.adaptation.traces import Trace, load_trace, rotated, write_csv
from common.inputs import InputFileError, load_json
from common.reports.run_report import RunReportError, load_summary, load_telemetry
from common.wire.link_model import RateSchedule

#: The simulated runs go into ``RUN_DIR/compare/seed-<n>/``.
COMPARE_DIR = "compare"
ENGINE_PROFILES = ("measured", "profile")
#: The link's settings a run folder without ``demo.json`` is simulated with (the demo's defaults).
DEFAULT_LINK = link_settings(DemoSettings())
#: Telemetry fields of the stages, per profile stage (the profiler's component names).
_STAGE_OF = {
    "backbone": "local",
    "clip": "local",
    "quantize": "local",
    "compression": "local",
    "decompression": "cloud",
    "head": "cloud",
    "cpm": "cloud",
}


class CompareError(ValueError):
    """A folder that is not a comparable run (names the folder and what is missing)."""


@dataclass(frozen=True)
class LiveRun:
    folder: Path
    summary: dict[str, Any]
    records: list[dict[str, Any]]
    settings: dict[str, Any]
    link: dict[str, Any]
    trace: Trace
    offset_s: float
    load_average: list[float] | None = None  # demo.json's, at the run's end


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = load_json(path)  # a regular file, bounded, strict (no NaN, no deep nesting)
    except InputFileError as exc:
        raise CompareError(str(exc)) from None
    if not isinstance(data, dict):
        raise CompareError(f"{path}: expected a JSON object")
    return data


def load_run(folder: Path) -> LiveRun:
    """A live run folder, checked: one clear error for what is missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CompareError(f"{folder}: no such folder")
    summary_path, telemetry_path = folder / "summary.json", folder / "telemetry.jsonl"
    for p in (summary_path, telemetry_path):
        if not p.is_file():
            raise CompareError(f"{folder}: not a run folder (no {p.name})")
    summary = _read_json(summary_path)
    if summary.get("level") == "simulated":
        raise CompareError(f"{folder}: a simulated run (compare takes a live run)")
    settings = summary.get("settings")
    if not isinstance(settings, dict) or "period_ms" not in settings:
        raise CompareError(f"{folder}/summary.json: no vehicle settings (not a vehicle's run)")
    try:
        records = load_telemetry(folder)  # each line's fields of the types read
        load_summary(folder)
    except RunReportError as exc:
        raise CompareError(str(exc)) from None
    for lineno, rec in enumerate(records, start=1):
        if rec.get("capture_time") is None:
            raise CompareError(f"{telemetry_path}: frame {lineno}: no capture_time")
    trace_path = folder / "trace.csv"
    if not trace_path.is_file():
        named = settings.get("trace")
        if not named or not Path(named).is_file():
            raise CompareError(f"{folder}: no trace.csv and no readable --trace in its settings")
        trace_path = Path(named)
    trace = load_trace(trace_path)
    demo_path = folder / RUN_SETTINGS
    demo = _read_json(demo_path) if demo_path.is_file() else {}
    link = {**DEFAULT_LINK, **{k: demo[k] for k in DEFAULT_LINK if k in demo}}
    t0 = settings.get("trace_t0")
    start = min(float(r["capture_time"]) for r in records)
    offset = max(0.0, start - float(t0)) if t0 is not None else 0.0
    load = demo.get("load_average")
    load = [float(x) for x in load] if isinstance(load, list) and load else None
    return LiveRun(folder, summary, records, settings, link, trace, offset, load)


def _get(doc: Mapping[str, Any] | None, *path: str) -> int | None:
    for k in path:
        if not isinstance(doc, Mapping):
            return None
        doc = doc.get(k)
    return int(doc) if isinstance(doc, int | float) and not isinstance(doc, bool) else None


def _less(a: int | None, b: int | None) -> int | None:
    return a - b if a is not None and b is not None else None


def datagram_accounting(run: LiveRun) -> dict[str, Any]:
    """Where the live run's datagrams went, hop by hop, from the three nodes' exit counters
    (``summary.json``'s node, ``link.json``, ``cloud.json``; a missing file gives ``None``s):
    ``lost_in_host`` counts those sent by one node and never received by the next (the link's own
    drops, its queue, loss and driver, are counted apart). Counted at each node's exit: the vehicle
    stops first, so a reply or two in flight then shows as lost downstream. The simulation loses
    none inside the host (its link loses only what ``--loss`` and the queue say)."""
    link = _read_json(run.folder / "link.json") if (run.folder / "link.json").is_file() else None
    cloud = _read_json(run.folder / "cloud.json") if (run.folder / "cloud.json").is_file() else None
    node = run.summary.get("node")
    up = {
        "vehicle_sent": _get(node, "endpoint", "sent"),
        "link_received": _get(link, "vehicle_endpoint", "received"),
        "link_dropped": None,
        "link_forwarded": _get(link, "up", "forwarded"),
        "cloud_received": _get(cloud, "endpoint", "received"),
    }
    down = {
        "cloud_sent": _get(cloud, "endpoint", "sent"),
        "link_received": _get(link, "down", "model", "offered"),
        "link_forwarded": _get(link, "down", "forwarded"),
        "vehicle_received": _get(node, "endpoint", "received"),
    }
    if isinstance(link, Mapping):
        drops = link.get("up", {}).get("model", {}).get("dropped", {})
        driver = link.get("up", {}).get("driver_dropped", {})
        up["link_dropped"] = int(sum(drops.values()) + sum(driver.values()))
    hops_up = [_less(up["vehicle_sent"], up["link_received"]),
               _less(up["link_forwarded"], up["cloud_received"])]  # fmt: skip
    hops_down = [_less(down["cloud_sent"], down["link_received"]),
                 _less(down["link_forwarded"], down["vehicle_received"])]  # fmt: skip
    incomplete = sum(1 for r in run.records if r.get("status") == "incomplete")
    return {
        "up": up,
        "down": down,
        "lost_in_host_up": sum(hops_up) if None not in hops_up else None,  # type: ignore[arg-type]
        "lost_in_host_down": sum(hops_down) if None not in hops_down else None,  # type: ignore[arg-type]
        "incomplete_frames": incomplete,
    }


# ------------------------------------------------------------------------------------ simulation


def _stat(values: Sequence[float]) -> tuple[float, float | None]:
    return float(np.mean(values)), float(np.std(values)) if len(values) > 1 else None


def measured_profile(base: Profile, records: Iterable[Mapping[str, Any]]) -> Profile:
    """``base`` with every stage the run timed replaced by its measured mean and spread.

    Per configuration the run delivered: each component named in the telemetry (``<name>_ms``,
    the engines' stage names) gets the mean and standard deviation of its values, and the payload
    the mean frame size on the wire (``bytes``); other components and configurations keep ``base``'s.
    """
    rows: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        if not r.get("lost") and not r.get("fallback"):
            rows.setdefault(str(r["config"]), []).append(r)
    configs = []
    for c in base.configs:
        sel = rows.get(str(c.key), [])
        if not sel:
            configs.append(c)
            continue
        comps = []
        for m in c.components:
            vals = [float(r[f"{m.name}_ms"]) for r in sel if r.get(f"{m.name}_ms") is not None]
            if vals and _STAGE_OF.get(m.name, m.stage) == m.stage:
                mean, std = _stat(vals)
                comps.append(
                    Component(name=m.name, stage=m.stage, mean_ms=mean, std_ms=std,
                              samples=len(vals), note="measured in the live run")
                )  # fmt: skip
            else:
                comps.append(m)
        sizes = [float(r["bytes"]) * 8 for r in sel if r.get("bytes")]
        update: dict[str, Any] = {"components": comps}
        if sizes:
            update["payload_bits"] = float(np.mean(sizes))
        configs.append(c.model_copy(update=update))
    return base.model_copy(update={"name": f"{base.name}+measured", "configs": configs})


def overhead_samples(records: Iterable[Mapping[str, Any]]) -> list[float]:
    """Per delivered hybrid frame ``e2e - local - upload - cloud``: what its latency holds besides
    its stages and its train (one-way delays, the reply's transfer, and live the nodes' own I/O,
    waits and loops)."""
    return [
        float(r["e2e_ms"]) - float(r["local_ms"]) - float(r["upload_ms"]) - float(r["cloud_ms"])
        for r in records
        if not r.get("lost") and not r.get("fallback")
        and all(r.get(k) is not None for k in ("e2e_ms", "local_ms", "upload_ms", "cloud_ms"))
    ]  # fmt: skip


def fixed_overhead_ms(records: Iterable[Mapping[str, Any]]) -> float | None:
    """The mean of :func:`overhead_samples`."""
    return _mean(overhead_samples(records))


#: The older overhead model (delay plus uniform jitter), :func:`bevsplit.compare_model.uniform_model`.
overhead_model = uniform_model


def sim_settings(
    run: LiveRun, *, seed: int, out: Path, extra_delay_ms: float = 0.0, jitter_ms: float = 0.0
) -> SimSettings:
    """The simulation's settings of a live run (one vehicle, one worker, as the demo runs);
    ``extra_delay_ms`` is added to the downlink's delay and ``jitter_ms`` is its jitter (the live
    nodes' measured overhead, :func:`overhead_model`)."""
    s, link = run.settings, run.link
    return SimSettings(
        duration_s=float(s.get("duration_s") or _span(run.records)),
        profile=str(run.summary.get("profile") or s.get("profile") or "paper"),
        trace=None,
        budget=float(s.get("budget", 1.0)),
        period_ms=float(s["period_ms"]),
        lat_max_ms=float(s["lat_max_ms"]),
        estimator=s.get("estimator", "ewma"),
        accuracy_tolerance=float(s.get("accuracy_tolerance", 0.0)),
        prior_mbps=float(s.get("prior_mbps", 10.0)),
        mode=s.get("mode", "adaptive"),
        split=s.get("split"),
        precision=s.get("precision", "fp16"),
        up_delay_ms=float(link["up_delay_ms"]),
        loss=float(link["loss"]),
        queue_bytes=int(link["queue_bytes"]),
        down_mbps=float(link["down_mbps"]),
        down_delay_ms=float(link["down_delay_ms"]) + max(0.0, extra_delay_ms),
        down_jitter_ms=max(0.0, jitter_ms),
        seed=seed,
        out=out,
    )


def _span(records: Sequence[Mapping[str, Any]]) -> float:
    t = [float(r["capture_time"]) for r in records]
    return max(t) - min(t) + 1e-3


def simulate_run(
    run: LiveRun,
    *,
    seed: int,
    out: Path,
    engine_profile: str = "measured",
    extra_delay_ms: float = 0.0,
    jitter_ms: float = 0.0,
    extra_draws_ms: np.ndarray | None = None,
    send_gaps_ms: Sequence[float] | None = None,
    first_delays_ms: Sequence[float] | None = None,
) -> list[dict[str, Any]]:
    """Simulate the live run with ``seed`` into ``out``; the simulated telemetry lines.

    ``extra_delay_ms`` and ``jitter_ms`` (the uniform overhead model) change the downlink's delay
    and jitter; ``extra_draws_ms`` and ``send_gaps_ms`` (the empirical one) are the values each
    reply's extra delay, each frame's send gap and each train's first datagram's delay are drawn from
    (:func:`bevsplit.compare_model.apply_overhead`)."""
    if engine_profile not in ENGINE_PROFILES:
        raise CompareError(f"engine profile {engine_profile!r}: expected one of {ENGINE_PROFILES}")
    s = sim_settings(run, seed=seed, out=out, extra_delay_ms=extra_delay_ms, jitter_ms=jitter_ms)
    profile = load_profile(s.profile)
    engine = profile
    if run.summary.get("engine", "torch") != "emulated" and engine_profile == "measured":
        engine = measured_profile(profile, run.records)
    trace = rotated(run.trace, run.offset_s)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(trace, out / "trace.csv")
    sched = RateSchedule.from_trace(trace, budget=s.budget, loop=True)
    sim = Simulation(s, profile, sched, engine_profile=engine)
    if any(x is not None for x in (extra_draws_ms, send_gaps_ms, first_delays_ms)):
        apply_overhead(
            sim, seed=seed, extra_ms=extra_draws_ms, gaps_ms=send_gaps_ms, first_ms=first_delays_ms
        )
    sim.run()
    sim.finish()
    with (out / "telemetry.jsonl").open() as f:
        return [json.loads(x) for x in f if x.strip()]


# --------------------------------------------------------------------------------------- figures


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def metrics(records: Sequence[Mapping[str, Any]], profile: Profile) -> dict[str, Any]:
    """The compared figures of one run's telemetry (see the module docstring)."""
    n = len(records)
    acc = {str(c.key): c.accuracy for c in profile.configs}
    done = [r for r in records if not r.get("lost") and r.get("e2e_ms") is not None]
    lat = [float(r["e2e_ms"]) for r in done]
    pairs = [(float(r["e2e_ms"]), float(r["predicted_ms"])) for r in done
             if r.get("predicted_ms") is not None and float(r["e2e_ms"]) > 0]  # fmt: skip
    est = [
        (float(r["bw_estimate_mbps"]), float(r["bw_true_mbps"]))
        for r in records
        if r.get("bw_estimate_mbps") is not None and r.get("bw_true_mbps") and not r.get("fallback")
    ]
    keys = sorted({str(r["config"]) for r in records})
    by_config = {}
    for k in keys:
        sel = [r for r in done if str(r["config"]) == k]
        ok = [(float(r["e2e_ms"]), float(r["predicted_ms"])) for r in sel
              if r.get("predicted_ms") is not None]  # fmt: skip
        by_config[k] = {
            "frames": sum(1 for r in records if str(r["config"]) == k),
            "mean_e2e_ms": _mean([float(r["e2e_ms"]) for r in sel]),
            "mean_abs_prediction_error_ms": _mean([abs(a - b) for a, b in ok]),
            "mean_rel_prediction_error": _mean([abs(a - b) / a for a, b in ok if a > 0]),
        }
    bad = sum(1 for r in records if r.get("violation") or r.get("lost"))
    accs = [acc[str(r["config"])] for r in records if str(r["config"]) in acc]
    return {
        "frames": n,
        "violation_rate": bad / n if n else None,
        "violations": sum(1 for r in records if r.get("violation")),
        "lost": sum(1 for r in records if r.get("lost")),
        "lost_rate": sum(1 for r in records if r.get("lost")) / n if n else None,
        "selection": {k: by_config[k]["frames"] / n for k in keys},
        "mean_accuracy": _mean(accs),
        "latency_p50_ms": _pct(lat, 50),
        "latency_p95_ms": _pct(lat, 95),
        "estimator_mean_abs_mbps": _mean([abs(e - t) for e, t in est]),
        "estimator_mean_rel": _mean([abs(e - t) / t for e, t in est]),
        "prediction_error_rel": _mean([abs(a - p) / a for a, p in pairs]),
        "prediction_error_ms": _mean([abs(a - p) for a, p in pairs]),
        "by_config": by_config,
    }


def mean_metrics(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The mean over runs of every figure (nested maps key by key; a key's mean over the runs
    that have it; ``None`` values left out)."""
    out: dict[str, Any] = {}
    keys: list[str] = []
    for r in runs:
        keys += [k for k in r if k not in keys]
    for k in keys:
        vals = [r[k] for r in runs if r.get(k) is not None]
        if not vals:
            out[k] = None
        elif isinstance(vals[0], Mapping):
            if k == "selection":  # a configuration a run never chose has share 0 there
                vals = [r.get(k) or {} for r in runs]
                names = sorted({n for v in vals for n in v})
                out[k] = {n: float(np.mean([v.get(n, 0.0) for v in vals])) for n in names}
            else:
                out[k] = mean_metrics(vals)
        else:
            out[k] = float(np.mean(vals))
    return out


def difference(live: Mapping[str, Any], sim: Mapping[str, Any]) -> dict[str, Any]:
    """Simulated minus live, figure by figure (a selection share missing on one side is 0)."""
    out: dict[str, Any] = {}
    for k in sorted(set(live) | set(sim), key=lambda x: (list(live) + list(sim)).index(x)):
        a, b = live.get(k), sim.get(k)
        if k == "selection":
            a, b = a or {}, b or {}
            out[k] = {n: b.get(n, 0.0) - a.get(n, 0.0) for n in sorted(set(a) | set(b))}
        elif isinstance(a, Mapping) or isinstance(b, Mapping):
            out[k] = difference(a or {}, b or {})
        elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
            out[k] = b - a
        else:
            out[k] = None
    return out


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None, "p50": None, "p95": None, "p99": None}
    a = np.asarray(values, float)
    p50, p95, p99 = (float(x) for x in np.percentile(a, [50, 95, 99]))
    return {"mean": float(a.mean()), "std": float(a.std()), "p50": p50, "p95": p95, "p99": p99}


def _fit_overhead(
    run: LiveRun, model: str, engine_profile: str, out: Path, say=None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The overhead model of ``run`` (``empirical`` or ``uniform``, :mod:`bevsplit.compare_model`):
    the keyword arguments of :func:`simulate_run` that apply it, and what it states. A first
    simulation with the run's seed (into ``out``) gives the simulation's own share."""
    first = int(run.settings.get("seed", 0))
    live_total = overhead_samples(run.records)
    gaps = firsts = None
    if model == "empirical":
        gaps = send_gaps(run.records)
        t0 = min(float(r["capture_time"]) for r in run.records) - run.offset_s
        firsts = first_datagram_delays(run.records, lambda t: t - t0)
    if say:
        say(f"measuring the simulated overhead of {run.folder} (seed {first}) ...")
    recs = simulate_run(
        run, seed=first, out=out, engine_profile=engine_profile, send_gaps_ms=gaps or None,
        first_delays_ms=firsts or None,
    )  # fmt: skip
    info: dict[str, Any] = {"model": model, "simulated_without": _mean(overhead_samples(recs))}
    if model == "uniform":
        sim_total = overhead_samples(recs)
        fit = uniform_model(live_total, sim_total) if sim_total else {"delay_ms": 0.0,
                                                                      "jitter_ms": 0.0}  # fmt: skip
        info |= {"added_to_downlink_delay": fit["delay_ms"], "downlink_jitter": fit["jitter_ms"]}
        return {"extra_delay_ms": fit["delay_ms"], "jitter_ms": fit["jitter_ms"]}, info
    live_rest, sim_rest = round_trip_rests(run.records), round_trip_rests(recs)
    extra = extra_delays(run.records, recs) if live_rest and sim_rest else None
    extra = extra if extra is not None and len(extra) else None
    info |= {
        "added_to_downlink_delay": float(np.mean(extra)) if extra is not None else 0.0,
        "downlink_jitter": None,
        "extra_delay": _stats(list(extra) if extra is not None else []),
        "send_gap": _stats(gaps or []),
        "first_datagram_delay": _stats(firsts or []),
        "round_trip_rest_live": _stats(live_rest),
        "round_trip_rest_simulated": _mean(sim_rest),
    }
    apply = {"extra_draws_ms": extra, "send_gaps_ms": gaps or None,
             "first_delays_ms": firsts or None}  # fmt: skip
    return apply, info


def _seed_task(task: tuple[Any, ...]) -> dict[str, Any]:
    """One seed's simulation of the live run and its metrics (a runner's task)."""
    run, seed, out, engine_profile, apply, profile = task
    recs = simulate_run(run, seed=seed, out=out, engine_profile=engine_profile, **apply)
    return metrics(recs, profile)


def compare_run(
    folder: Path,
    *,
    seeds: int = 1,
    engine_profile: str = "measured",
    overhead: bool = True,
    overhead_model: str = "empirical",
    share_slack: float = SHARE_SLACK,
    say=None,
    runner: Runner | None = None,
) -> dict[str, Any]:
    """Simulate the live run in ``folder`` with ``seeds`` seeds; the comparison (with the seeds'
    spread and the selection target, ``share_slack`` its slack as a fraction). The seeds are
    independent simulations, run by ``runner`` (:mod:`bevsplit.runner`; default: here, one after
    the other).

    With ``overhead`` the simulated runs carry the live nodes' measured overhead
    (:mod:`bevsplit.compare_model`): ``empirical`` (default) draws each frame's send gap and each
    reply's extra downlink delay from the live run's own values; ``uniform`` adds one downlink delay
    and a uniform jitter with the live overhead's mean and variance. Either sits where the live
    vehicle's latency model sees it, so the simulated controller's predictions carry it as the
    live one's do. A first simulation (the run's seed, ``compare/uncalibrated``) gives the
    simulation's own share of it."""
    if seeds < 1:
        raise CompareError(f"--seeds must be at least 1, got {seeds}")
    if overhead_model not in OVERHEAD_MODELS:
        raise CompareError(
            f"overhead model {overhead_model!r}: expected one of {', '.join(OVERHEAD_MODELS)}"
        )
    run = load_run(folder)
    profile = load_profile(str(run.summary.get("profile") or "paper"))
    live = metrics(run.records, profile)
    first = int(run.settings.get("seed", 0))
    base = run.folder / COMPARE_DIR
    live_samples = overhead_samples(run.records)
    apply: dict[str, Any] = {}
    info: dict[str, Any] = {"model": "none", "simulated_without": None,
                            "added_to_downlink_delay": 0.0, "downlink_jitter": 0.0}  # fmt: skip
    if overhead and live_samples:
        apply, info = _fit_overhead(run, overhead_model, engine_profile, base / "uncalibrated", say)
    if say:
        say(f"simulating {folder} with seeds {first}..{first + seeds - 1} ...")
    tasks = [(run, first + i, base / f"seed-{first + i}", engine_profile, apply, profile)
             for i in range(seeds)]  # fmt: skip
    own = runner is None
    runner = InProcess() if runner is None else runner
    try:
        per_seed = runner.map(_seed_task, tasks)  # in the seeds' order, whatever runs them
    finally:
        if own:
            runner.close()
    sim = mean_metrics(per_seed)
    engine = run.summary.get("engine", "torch")
    return {
        "run": str(run.folder),
        "engine": engine,
        "profile": profile.name,
        "simulated_engine_profile": (
            profile.name
            if engine == "emulated" or engine_profile == "profile"
            else f"{profile.name} with the run's measured stage times"
        ),
        "trace_offset_s": run.offset_s,
        "load_average": run.load_average,
        "live_datagrams": datagram_accounting(run),
        "overhead_ms": {
            "live": _mean(live_samples),
            "live_std": float(np.std(live_samples)) if live_samples else None,
            "live_p99": _pct(live_samples, 99),
            **info,
        },
        "seeds": [first + i for i in range(seeds)],
        "seed_mean": "each simulated figure is the mean over the seeds",
        "live": live,
        "simulated": sim,
        "difference": difference(live, sim),
        "simulated_spread": seed_spread(per_seed),
        "selection_target": selection_target(live, per_seed, profile, share_slack),
        "simulated_by_seed": per_seed,
    }


# ------------------------------------------------------------------------------------------ table

_ROWS = (
    ("frames", "frames", "{:.0f}"),
    ("violation_rate", "violation rate (violated or lost)", "{:.1%}"),
    ("lost", "lost frames", "{:.1f}"),
    ("mean_accuracy", "mean accuracy", "{:.4f}"),
    ("latency_p50_ms", "latency p50, ms", "{:.1f}"),
    ("latency_p95_ms", "latency p95, ms", "{:.1f}"),
    ("estimator_mean_rel", "estimator error (mean relative)", "{:.1%}"),
    ("estimator_mean_abs_mbps", "estimator error, Mbit/s", "{:.2f}"),
    ("prediction_error_rel", "e2e prediction error (per frame)", "{:.1%}"),
)


def _fmt(fmt: str, v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return fmt.format(v)


def _spread(fmt: str, band: Mapping[str, float] | None) -> str:
    """``min-max (std)`` of the seeds; blank where there is none."""
    if not band:
        return ""
    return f"{_fmt(fmt, band['min'])}-{_fmt(fmt, band['max'])} ({_fmt(fmt, band['std'])})"


def _verdict(share: Mapping[str, Any] | None) -> str:
    if not share:
        return ""
    if share["within"]:
        return "ok"
    if share["traded_with"]:
        return f"traded with {share['traded_with']}"
    return "outside"


def print_comparison(result: Mapping[str, Any], console) -> None:
    live, sim, diff = result["live"], result["simulated"], result["difference"]
    n = len(result["seeds"])
    spread = result.get("simulated_spread") or {}
    target = result.get("selection_target") or {}
    t = Table(title=f"live vs simulated: {result['run']} ({result['engine']} engine)")
    for c in ("figure", "live", f"simulated (mean of {n} seed{'s' * (n > 1)})", "sim - live",
              "seeds: min-max (std)", "target"):  # fmt: skip
        t.add_column(c, justify="left" if c in ("figure", "target") else "right")
    for key, label, fmt in _ROWS:
        d = diff.get(key)
        dfmt = "{:+" + fmt[2:]
        t.add_row(label, _fmt(fmt, live.get(key)), _fmt(fmt, sim.get(key)), _fmt(dfmt, d),
                  _spread(fmt, spread.get(key)), "")  # fmt: skip
    for k, d in diff["selection"].items():
        t.add_row(
            f"share {k}",
            _fmt("{:.1%}", live["selection"].get(k, 0.0)),
            _fmt("{:.1%}", sim["selection"].get(k, 0.0)),
            _fmt("{:+.1%}", d),
            _spread("{:.1%}", (spread.get("selection") or {}).get(k)),
            _verdict((target.get("shares") or {}).get(k)),
        )
    for k in sorted(set(live["by_config"]) | set(sim.get("by_config") or {})):
        a = live["by_config"].get(k, {})
        b = (sim.get("by_config") or {}).get(k, {})
        t.add_row(
            f"{k}: mean e2e, ms (|pred. err.|)",
            f"{_fmt('{:.1f}', a.get('mean_e2e_ms'))} ({_fmt('{:.1f}', a.get('mean_abs_prediction_error_ms'))})",
            f"{_fmt('{:.1f}', b.get('mean_e2e_ms'))} ({_fmt('{:.1f}', b.get('mean_abs_prediction_error_ms'))})",
            _fmt("{:+.1f}", (diff["by_config"].get(k) or {}).get("mean_e2e_ms")), "", "",
        )  # fmt: skip
    over = result["overhead_ms"]
    added = (
        f"drawn from the live values: send gap mean {_fmt('{:.2f}', (over.get('send_gap') or {}).get('mean'))} ms, "
        f"extra downlink delay mean {_fmt('{:.2f}', over.get('added_to_downlink_delay'))} ms"
        if over.get("model") == "empirical"
        else f"added to the simulated downlink: delay "
        f"{_fmt('{:.2f}', over.get('added_to_downlink_delay'))} ms, jitter "
        f"{_fmt('{:.2f}', over.get('downlink_jitter'))} ms"
    )  # fmt: skip
    t.caption = (
        f"simulated engine profile: {result['simulated_engine_profile']}; trace offset "
        f"{result['trace_offset_s']:.2f} s; seeds {result['seeds']}; live overhead "
        f"{_fmt('{:.2f}', over['live'])} ms (p99 {_fmt('{:.2f}', over.get('live_p99'))}), "
        f"model {over.get('model')}: {added}"
    )
    acct = result.get("live_datagrams") or {}
    if acct:
        t.caption += (
            f"; live datagrams lost inside the host: up {_fmt('{:d}', acct.get('lost_in_host_up'))}"
            f" of {_fmt('{:d}', (acct.get('up') or {}).get('vehicle_sent'))}, down "
            f"{_fmt('{:d}', acct.get('lost_in_host_down'))}; frames incomplete "
            f"{acct.get('incomplete_frames', 0)}"
        )
    console.print(t)
    if target:
        verdict = "met" if target["met"] else "NOT met"
        console.print(f"selection target {verdict}: {target['rule']}")
