"""``bevsplit fleet``: the fleet study by simulation (:mod:`bevsplit.fleet`)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager

from rich.table import Table

from bevsplit.console import make_console
from bevsplit.fleet_settings import FleetSettings, parse_city
from bevsplit.runner import Runner, RunnerError, make_runner
from common.adaptation.profile import ProfileError, load_profile
from common.cli.errors import fail
from common.cli.options import node_command


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


@node_command(FleetSettings, "fleet")
def fleet(settings: FleetSettings) -> None:
    """Sweep vehicles per cell x cloud workers by simulation (by default in one shared cell);
    print per point the violation rate, the mean accuracy and the simulation's speed; write
    fleet.json and fleet.png (violation rate and accuracy against vehicles, a line per worker
    count) in --out, and the table as JSON to --json.

    Every option is also an environment variable, named in its help (BEVSPLIT_FLEET_ + the
    field name); flags win, and an unknown BEVSPLIT_FLEET_* variable is refused."""
    # Lazy: the simulation imports the CPM and pipeline modules (torch), which --help need not wait for.
    from bevsplit.fleet import point_settings, run_study, study_json
    from bevsplit.simulation import loop_note, uplink_trace
    from common.reports.fleet_plots import coordination_figure, fleet_figure, study_title

    s = settings
    console = make_console()
    if s.city is not None:
        _city(s, console)
        return

    for cell in s.cell_names():  # a trace shorter than the run loops: say so, once per cell
        ps = point_settings(s, 1, 1, cell)
        note = loop_note(ps, uplink_trace(ps))
        if note is not None:
            console.print(note, markup=False, highlight=False)

    def progress(p) -> None:
        console.print(
            f"{p.cell:>17} {p.adaptation:<11} {p.capacity_mbps:6.1f} Mbit/s  "
            f"vehicles {p.vehicles:>4}  workers {p.workers:>3}: violations "
            f"{_pct(p.violation_rate)}, accuracy {_num(p.mean_accuracy)}, "
            f"{p.speed:.1f}x real time ({p.cpu_speed:.1f}x per CPU second)"
        )

    try:
        with _runner(s) as runner:
            points = run_study(s, progress, runner)
    except (ProfileError, ValueError, OSError, RunnerError) as exc:
        fail(str(exc), "fleet")
    doc = study_json(s, points)
    (s.out / "fleet.json").write_text(json.dumps(doc, indent=2) + "\n")
    title = study_title(doc)
    accuracy = load_profile(s.profile).accuracy_metric.label
    fleet_figure(doc["points"], s.out / "fleet.png", title, accuracy)
    if len(s.adaptations()) > 1:
        coordination_figure(doc["best_over_workers"], s.out / "coordination.png", title)
    table = Table(title=f"fleet study: {title}")
    # The adaptation and capacity columns only where they are swept (an 80-column terminal).
    lead = (
        ["cell"]
        + (["adaptation"] if len(s.adaptations()) > 1 else [])
        + (["cell Mbit/s"] if len(s.budgets()) > 1 else [])
    )
    for col in (*lead, "vehicles", "workers", "frames", "violation rate", "mean accuracy",
                "accuracy within deadline", "wall s", "speed (sim s / wall s)", "CPU s",
                "sim s / CPU s"):  # fmt: skip
        table.add_column(col, justify="right")
    for p in points:
        first = {
            "cell": p.cell,
            "adaptation": p.adaptation,
            "cell Mbit/s": f"{p.capacity_mbps:.1f}",
        }
        table.add_row(
            *(first[c] for c in lead), str(p.vehicles), str(p.workers), str(p.frames),
            _pct(p.violation_rate),
            _num(p.mean_accuracy), _num(p.accuracy_within_deadline), f"{p.wall_s:.1f}",
            f"{p.speed:.1f}", f"{p.cpu_s:.1f}", f"{p.cpu_speed:.1f}",
        )  # fmt: skip
    console.print(table)
    if len(s.adaptations()) > 1:
        best = Table(title="accuracy within the deadline, best over the workers swept")
        for col in ("cell", "Mbit/s", "vehicles", "adaptation", "accuracy within deadline",
                    "violation rate", "workers needed"):  # fmt: skip
            best.add_column(col, justify="right")
        rows = sorted(doc["best_over_workers"], key=lambda r: (r["capacity_mbps"], r["vehicles"]))
        for r in rows:
            best.add_row(
                r["cell"], f"{r['capacity_mbps']:.1f}", str(r["vehicles"]), r["adaptation"],
                _num(r["accuracy_within_deadline"]), _pct(r["violation_rate"]),
                str(r["workers_needed"]),
            )  # fmt: skip
        console.print(best)
    if s.json_out is not None:
        s.json_out.parent.mkdir(parents=True, exist_ok=True)
        s.json_out.write_text(json.dumps(doc, indent=2) + "\n")
    extra = f", {s.out}/coordination.png" if len(s.adaptations()) > 1 else ""
    console.print(f"wrote {s.out}/fleet.json, {s.out}/fleet.png{extra}")


@contextmanager
def _runner(s: FleetSettings) -> Iterator[Runner]:
    """The study's runner (``--jobs``, ``--ray``), closed (Ray shut down) at the end."""
    runner = make_runner(s.jobs, s.ray)
    try:
        yield runner
    finally:
        runner.close()


def _city(s: FleetSettings, console) -> None:
    """``--city``: run it, print the city's figures and speed (bevsplit.city)."""
    # Lazy: as in fleet(), the simulation imports torch.
    from bevsplit.city import run_city
    from bevsplit.simulation import loop_note, uplink_trace

    try:
        city = parse_city(s.city or "")
        note = loop_note(s, uplink_trace(s.model_copy(update={"trace_cell": s.trace_cell or (
            None if s.trace is not None else "5g-mmwave-driving")})))  # fmt: skip
        if note is not None:
            console.print(note, markup=False, highlight=False)
        run = run_city(s)
    except (ProfileError, ValueError, OSError, RunnerError) as exc:
        fail(str(exc), "fleet")
    t = run.doc["totals"]
    console.print(
        f"city {city} ({t['vehicles']} vehicles, --cloud {s.cloud}, {s.cell_model} level) on "
        f"{run.runner}: {t['frames']} frames, violations {_pct(t['violation_rate'])}, accuracy "
        f"within deadline {_num(t['accuracy']['in_time'])}; {s.duration_s:g} simulated s in "
        f"{run.wall_s:.1f} wall s ({run.speed:.2f}x real time, {run.cpu_s:.1f} CPU s)"
    )
    console.print(f"wrote {s.out}/city.json")
