"""Where a fleet simulation's time goes, by the live cores' entry points, and the speed that the
per-datagram path alone allows.

One point of ``bevsplit fleet`` (by default 100 vehicles in a shared cell, 1 worker, 60 simulated
seconds; the fleet study's other defaults) is simulated twice in this process:

- **plain**: as ``bevsplit fleet`` runs it; its wall time and speed (simulated seconds per wall
  second) are the point's, the simulation's set-up and its files included;
- **instrumented**: the same run with a timer around every call the simulation makes into the
  cores (:class:`~cloud.protocol.CloudProtocol`, :class:`~vehicle.protocol.VehicleProtocol`,
  :class:`~common.wire.cell.SharedCell`, the emulated engines, the telemetry line). None of these
  calls is made from inside another, so their times add up; what is left of the run is the event
  loop's own (heap, dispatch). Each timer costs about a microsecond, so this run is slower.

Each entry point is put on one of the paths:

- ``datagram``: the uplink's datagrams. ``cell.up.push_train`` queues a vehicle's released
  datagrams (making and signing each one the queue accepts), ``cell.up.pop_due`` serialises them at
  the cell's rate and hands out the due ones, ``cloud.receive_datagram`` parses, verifies,
  replay-checks and reassembles each. Their count is fixed by the cell's capacity (its trace in
  1400-byte datagrams), not by the vehicles;
- ``frame``: everything a frame costs once (the vehicle's cycle and optPar, the engines' drawn
  stages, the cloud's compute and reply, the reply's way down, the telemetry line);
- ``timer``: the nodes' timers (incomplete frames given up, stale jobs, pacing);
- ``loop``: the rest of the run.

``ceiling_speed`` is the speed the simulation could not exceed with every path but the datagram
path costing nothing: simulated seconds over the datagram path's seconds.
"""

from __future__ import annotations

import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bevsplit.benchmarks.report import BenchError, emit
from bevsplit.fleet import point_settings, run_point
from bevsplit.fleet_settings import FleetSettings
from bevsplit.simulation import Simulation, build_simulation
from bevsplit.simulation_settings import MAX_VEHICLES

TARGET_SPEED = 10.0  # issue 12: at least 10x real time for 100 vehicles

#: (object, method, path) of every entry point timed; the object is named as :func:`_targets` does.
ENTRY_POINTS: tuple[tuple[str, str, str], ...] = (
    ("cell.up", "push_train", "datagram"),
    ("cell.up", "push", "datagram"),
    ("cell.up", "pop_due", "datagram"),
    ("cell.up", "next_deadline", "datagram"),
    ("cloud", "receive_datagram", "datagram"),
    ("vehicle", "runs_to_send", "frame"),
    ("vehicle", "frame_encoded", "frame"),
    ("vehicle", "onboard_done", "frame"),
    ("vehicle", "receive_datagram", "frame"),
    ("vehicle", "next_event", "frame"),
    ("vehicle", "get_timer", "frame"),
    ("vehicle", "start", "frame"),
    ("engine", "encode", "frame"),
    ("engine", "onboard", "frame"),
    ("cloud_engine", "process", "frame"),
    ("cloud", "frame_computed", "frame"),
    ("cloud", "datagrams_to_send", "frame"),
    ("cloud", "next_event", "frame"),
    ("cell.down", "push", "frame"),
    ("cell.down", "pop_due", "frame"),
    ("cell.down", "next_deadline", "frame"),
    ("sim", "_emit", "frame"),
    ("vehicle", "handle_timer", "timer"),
    ("cloud", "handle_timer", "timer"),
    ("cloud", "get_timer", "timer"),
)
PATHS = ("datagram", "frame", "timer", "loop")


def _targets(sim: Simulation) -> dict[str, list[Any]]:
    """The instances behind each object name of :data:`ENTRY_POINTS`."""
    vehicles = list(sim.vehicles.values())
    out: dict[str, list[Any]] = {
        "sim": [sim],
        "cloud": [sim.cloud],
        "cloud_engine": [sim.cloud_engine],
        "vehicle": [v.protocol for v in vehicles],
        "engine": [v.engine for v in vehicles],
    }
    for direction, cell in sim.cells.items():
        out[f"cell.{direction}"] = [cell]
    return out


def _instrument(sim: Simulation, seconds: Counter[str], calls: Counter[str]) -> None:
    """Put a timer around every entry point (as an instance attribute over the method)."""
    clock = time.perf_counter
    targets = _targets(sim)
    for obj, method, _ in ENTRY_POINTS:
        name = f"{obj}.{method}"
        for target in targets.get(obj, []):
            setattr(target, method, _timed(getattr(target, method), name, seconds, calls, clock))


def _timed(
    f: Callable[..., Any], name: str, seconds: Counter[str], calls: Counter[str], clock
) -> Callable[..., Any]:
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        try:
            return f(*args, **kwargs)
        finally:
            seconds[name] += clock() - t0
            calls[name] += 1

    return timed


def instrumented_run(s: FleetSettings, vehicles: int, workers: int) -> dict[str, Any]:
    """One point with every entry point timed: per entry point its calls and seconds, the
    loop's seconds, and the counts the per-unit costs are taken over."""
    sim = build_simulation(point_settings(s, vehicles, workers))
    seconds: Counter[str] = Counter()
    calls: Counter[str] = Counter()
    _instrument(sim, seconds, calls)
    t0 = time.perf_counter()
    sim.run()
    run_s = time.perf_counter() - t0
    per_vehicle = sim.finish()
    up = list(sim.cell_report()["up"].values()) if sim.cells else []
    return {
        "run_s": run_s,
        "seconds": dict(seconds),
        "calls": dict(calls),
        "frames": sum(x["frames"] for x in per_vehicle.values()),
        "datagrams_delivered": sum(c["delivered"] for c in up),
        "datagrams_accepted": sum(c["serialised"] for c in up),
    }


def rows_of(measured: dict[str, Any], simulated_s: float) -> list[dict[str, Any]]:
    """One row per entry point called, then one per path (entry ``all``; ``loop``: the rest of
    the run)."""
    run_s = measured["run_s"]
    path_of = {f"{o}.{m}": p for o, m, p in ENTRY_POINTS}
    rows = []
    for name, secs in sorted(measured["seconds"].items(), key=lambda kv: -kv[1]):
        n = measured["calls"][name]
        rows.append({
            "entry": name, "path": path_of[name], "calls": n, "s": secs,
            "share": secs / run_s if run_s > 0 else None, "us_per_call": 1e6 * secs / n,
        })  # fmt: skip
    per_path = Counter({p: 0.0 for p in PATHS})
    for row in rows:
        per_path[row["path"]] += row["s"]
    per_path["loop"] = max(run_s - sum(per_path[p] for p in PATHS[:-1]), 0.0)
    units = {"datagram": measured["datagrams_delivered"], "frame": measured["frames"]}
    for p in PATHS:
        n = units.get(p)
        rows.append({
            "entry": "all", "path": p, "calls": None, "s": per_path[p],
            "share": per_path[p] / run_s if run_s > 0 else None,
            "us_per_unit": 1e6 * per_path[p] / n if n else None,
            "unit": {"datagram": "delivered datagram", "frame": "frame"}.get(p),
            "ceiling_speed": simulated_s / per_path[p] if p == "datagram" and per_path[p] else None,
        })  # fmt: skip
    return rows


def run(
    *, vehicles: int, workers: int, duration_s: float, seed: int, json_out: Path | None
) -> dict[str, Any]:
    if not 1 <= vehicles <= MAX_VEHICLES:
        raise BenchError(f"--vehicles must be in 1..{MAX_VEHICLES}, got {vehicles}")
    if not 1 <= workers <= 1024:
        raise BenchError(f"--workers must be in 1..1024, got {workers}")
    if not 0 < duration_s <= 86400:
        raise BenchError(f"--duration must be in (0, 86400] s, got {duration_s}")
    with tempfile.TemporaryDirectory(prefix="bevsplit-bench-sim-") as tmp:
        folder = Path(tmp)  # the run folders are not kept
        s = FleetSettings(
            duration_s=duration_s, seed=seed, out=folder / "plain",
            sweep_vehicles=str(vehicles), sweep_workers=str(workers),
        )  # fmt: skip
        plain = run_point(s, vehicles, workers)
        measured = instrumented_run(
            s.model_copy(update={"out": folder / "instrumented"}), vehicles, workers
        )
    if measured["frames"] != plain.frames:  # the runs are deterministic: the timers changed it
        raise BenchError(f"the instrumented run made {measured['frames']} frames, the plain one "
                         f"{plain.frames}")  # fmt: skip
    rows = rows_of(measured, duration_s)
    datagram = next(r for r in rows if r["entry"] == "all" and r["path"] == "datagram")
    summary = {
        "vehicles": vehicles, "workers": workers, "simulated_s": duration_s, "seed": seed,
        "frames": measured["frames"], "datagrams_delivered": measured["datagrams_delivered"],
        "datagrams_accepted": measured["datagrams_accepted"],
        "plain_wall_s": plain.wall_s, "plain_cpu_s": plain.cpu_s, "speed": plain.speed,
        "cpu_speed": plain.cpu_speed, "instrumented_run_s": measured["run_s"],
        "datagram_path_us": datagram["us_per_unit"], "ceiling_speed": datagram["ceiling_speed"],
        "target_speed": TARGET_SPEED,
    }  # fmt: skip
    emit(
        f"bench sim: {vehicles} vehicles, {workers} worker(s), {duration_s:g} simulated s "
        f"(plain run: {plain.wall_s:.1f} s wall, speed {plain.speed:.2f}x; "
        f"the datagram path alone allows {datagram['ceiling_speed'] or float('nan'):.2f}x; "
        f"target {TARGET_SPEED:g}x)",
        rows,
        json_out,
        extra={"summary": summary},
    )
    return summary
