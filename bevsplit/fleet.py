"""``bevsplit fleet``: a fleet study by simulation. Vehicles per cell x cloud workers, each point
one run of :mod:`bevsplit.simulation` (by default in a shared cell, :mod:`common.wire.cell`).

Per point: the violation rate (frames violated or lost over frames), the mean accuracy of the
chosen configurations and the accuracy within the deadline (both from the simulation's summary,
:func:`vehicle.summary.accuracy_summary`: a late or lost frame scores 0), the frames, and the simulation's
speed (simulated seconds per wall second, the whole point: building, running, writing; and per CPU
second of its process, which the machine's other load does not change). The study
writes ``fleet.json`` and the figure ``fleet.png`` (:mod:`common.reports.fleet_plots`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from typing import Any

from bevsplit.fleet_settings import FleetSettings
from bevsplit.simulation import run_simulation
from bevsplit.simulation_settings import SimSettings
from common.adaptation.profile import load_profile


@dataclass(frozen=True)
class FleetPoint:
    """One point of the study."""

    vehicles: int
    workers: int
    frames: int
    violation_rate: float | None
    mean_accuracy: float | None
    accuracy_within_deadline: float | None
    simulated_s: float
    wall_s: float
    cpu_s: float  # the point's process time (the machine's other load left out)

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def cpu_speed(self) -> float:
        """Simulated seconds per second of the process's CPU time."""
        return self.simulated_s / self.cpu_s if self.cpu_s > 0 else float("inf")

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "speed": self.speed, "cpu_speed": self.cpu_speed}


def point_settings(s: FleetSettings, vehicles: int, workers: int) -> SimSettings:
    """The simulation of one point: the study's settings with these counts, in its own folder."""
    fields = {k: getattr(s, k) for k in SimSettings.model_fields}
    fields.update(vehicles=vehicles, workers=workers, out=s.out / f"v{vehicles}-w{workers}")
    # Validated already (as FleetSettings); constructing skips BEVSPLIT_SIMULATE_* variables.
    return SimSettings.model_construct(**fields)


def run_point(s: FleetSettings, vehicles: int, workers: int) -> FleetPoint:
    ps = point_settings(s, vehicles, workers)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = run_simulation(ps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    accuracy = summary["accuracy"]  # vehicle.summary.accuracy_summary, over the fleet
    return FleetPoint(
        vehicles=vehicles,
        workers=workers,
        frames=summary["frames"],
        violation_rate=summary["violation_rate"],
        mean_accuracy=accuracy["mean"],
        accuracy_within_deadline=accuracy["in_time"],
        simulated_s=s.duration_s,
        wall_s=wall,
        cpu_s=cpu,
    )


def run_study(
    s: FleetSettings, progress: Callable[[FleetPoint], None] | None = None
) -> list[FleetPoint]:
    """Every point (workers outer, vehicles inner), ``s.jobs`` at a time in their own processes
    (each point is deterministic on its own: the same results whatever the jobs)."""
    load_profile(s.profile)  # a bad profile fails here, once
    s.out.mkdir(parents=True, exist_ok=True)
    grid = [(n, w) for w in s.worker_counts() for n in s.vehicle_counts()]
    if s.jobs == 1:
        points = []
        for n, w in grid:
            points.append(run_point(s, n, w))
            if progress is not None:
                progress(points[-1])
        return points
    with ProcessPoolExecutor(max_workers=s.jobs) as pool:
        futures = [pool.submit(run_point, s, n, w) for n, w in grid]
        for f in as_completed(futures):
            if progress is not None:
                progress(f.result())
        return [f.result() for f in futures]


def study_json(s: FleetSettings, points: list[FleetPoint]) -> dict[str, Any]:
    return {
        "cell": s.cell,
        "profile": s.profile,
        "duration_s": s.duration_s,
        "period_ms": s.period_ms,
        "lat_max_ms": s.lat_max_ms,
        "estimator": s.estimator,
        "seed": s.seed,
        "points": [p.as_dict() for p in points],
    }
