"""Offline tools: ``bevsplit evaluate`` and ``bevsplit trace list|show|synth|stats|convert``."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from bevsplit.console import make_console
from bevsplit.offline_settings import (
    EvaluateSettings,
    TraceConvertSettings,
    TraceFileFields,
    TraceFormatField,
    TraceListSettings,
    TraceShowSettings,
    TraceStatsSettings,
    TraceSynthSettings,
)
from common.adaptation.cells import CELLS, get_cell
from common.adaptation.profile import ProfileError, load_profile
from common.adaptation.traces import TraceError, load_trace, synth_trace, to_csv
from common.cli.errors import fail
from common.cli.files import check_output, write_output
from common.cli.options import node_command

console = make_console()
trace_app = typer.Typer(
    name="trace", help="Bandwidth traces: synthesise, inspect, convert.", no_args_is_help=True
)


def _load(path: Path, how: TraceFormatField):
    """``path`` read as ``how`` says (a :class:`TraceFileFields`, or a format alone)."""
    column = how.column if isinstance(how, TraceFileFields) else None
    interval = how.interval if isinstance(how, TraceFileFields) else 1.0
    try:
        return load_trace(path, format=how.format, column=column, interval_s=interval)
    except TraceError as exc:
        fail(str(exc))


@trace_app.command("list")
@node_command(TraceListSettings, "trace list")
def trace_list(settings: TraceListSettings) -> None:
    """The cell catalogue: LTE and 5G uplinks synthesised from published recordings."""
    rows = [
        {"name": c.name, "technology": c.technology, "mean_mbps": c.mean_mbps,
         "std_mbps": c.std_mbps, "duration_s": c.duration_s, "autocorr": c.autocorr,
         "source": c.source}
        for c in CELLS.values()
    ]  # fmt: skip
    if settings.as_json:
        print(json.dumps(rows, indent=2))
        return
    table = Table(title="cells (bevsplit trace show NAME; --trace-cell NAME)")
    for col in ("name", "technology", "mean Mbit/s", "std Mbit/s", "duration s", "source"):
        table.add_column(col, justify="left" if col in ("name", "source") else "right")
    for r in rows:
        table.add_row(
            r["name"], r["technology"], f"{r['mean_mbps']:.2f}", f"{r['std_mbps']:.2f}",
            f"{r['duration_s']:g}", r["source"],
        )  # fmt: skip
    console.print(table)


@trace_app.command("show")
@node_command(TraceShowSettings, "trace show")
def trace_show(
    settings: TraceShowSettings,
    name: str = typer.Argument(
        ..., help="A cell of the catalogue (bevsplit trace list) or a trace file."
    ),
) -> None:
    """Duration, mean and percentiles of a catalogue cell's trace (or of a trace file)."""
    if name in CELLS:
        trace = get_cell(name).trace(settings.seed)
    elif Path(name).exists():
        trace = _load(Path(name), settings)
    else:
        fail(f"{name[:60]!r} is neither a cell of the catalogue ({', '.join(CELLS)}) nor a file")
    if settings.as_json:
        print(json.dumps({"name": trace.name, **trace.stats()}, indent=2))
    else:
        _print_stats(trace, name)


@trace_app.command("synth")
@node_command(TraceSynthSettings, "trace synth")
def trace_synth(settings: TraceSynthSettings) -> None:
    """Write a seeded synthetic trace (log-normal AR(1), exact mean and std)."""
    s, out = settings, settings.out
    check_output(out, "--out")
    try:
        trace = synth_trace(s.mean, s.std, s.duration, s.interval, s.autocorr, s.seed)
    except TraceError as exc:
        fail(str(exc))
    write_output(out, to_csv(trace), "--out")
    _print_stats(trace, str(out))


@trace_app.command("stats")
@node_command(TraceStatsSettings, "trace stats")
def trace_stats(
    settings: TraceStatsSettings, path: Path = typer.Argument(..., help="Trace file.")
) -> None:
    """Duration, mean, std and percentiles of a trace."""
    trace = _load(path, settings)
    if settings.as_json:
        print(json.dumps({"name": trace.name, **trace.stats()}, indent=2))
    else:
        _print_stats(trace, str(path))


@trace_app.command("convert")
@node_command(TraceConvertSettings, "trace convert")
def trace_convert(
    settings: TraceConvertSettings,
    src: Path = typer.Argument(..., help="Trace file in any supported format."),
    dst: Path = typer.Argument(..., help="CSV file to write (time_s,bandwidth_mbps)."),
) -> None:
    """Convert a trace to the CSV format."""
    check_output(dst, "DST")
    trace = _load(src, settings)
    write_output(dst, to_csv(trace), "DST")
    console.print(f"wrote {dst} ({len(trace)} samples, {trace.duration_s:g} s)")


def _print_stats(trace, label: str) -> None:
    s = trace.stats()
    table = Table(title=f"trace {label}")
    table.add_column("statistic")
    table.add_column("value", justify="right")
    for key, value in s.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)


@node_command(EvaluateSettings, "evaluate")
def evaluate(settings: EvaluateSettings) -> None:
    """The paper's trace-based evaluation: dynamic vs static policies over (lat_max, budget)."""
    # Lazy: the console script mounts every command; the evaluation's modules (numpy, pydantic,
    # rich's progress) load only when this command runs (they double the start-up time).
    from rich.progress import track

    from common.adaptation.evaluation import DEFAULT_BUDGETS, DEFAULT_LAT_MAX_MS
    from common.adaptation.evaluation import evaluate as run_evaluation

    s, out = settings, settings.out
    tr = _load(s.trace, s) if s.trace is not None else synth_trace(seed=s.seed)
    try:
        prof = load_profile(s.profile)
    except ProfileError as exc:
        fail(str(exc))
    if s.enable_onboard:
        prof = prof.with_enabled(["onboard"])
    grid_l = tuple(s.lat_max) if s.lat_max else DEFAULT_LAT_MAX_MS
    grid_b = tuple(s.budget) if s.budget else DEFAULT_BUDGETS
    try:
        result = run_evaluation(
            tr,
            prof,
            grid_l,
            grid_b,
            estimator=s.estimator,
            rate_hz=s.rate_hz,
            down_mbps=s.down_mbps,
            late_fallback=s.late_fallback,
            progress=lambda it: track(
                it, description="evaluating budgets", console=console, transient=True
            ),
        )
    except ValueError as exc:
        fail(str(exc))
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _write_csv(summary["rows"], out / "summary.csv")
    written = ["summary.json", "summary.csv"]
    if s.plots:
        from common.reports.evaluation_plots import plot_all  # lazy: as in evaluate()

        written += [p.name for p in plot_all(result, out)]
    _print_summary(result)
    console.print(f"wrote {', '.join(written)} to {out}/")


#: ``summary.csv``'s columns. ``mean_accuracy`` is in the profile's accuracy metric (the summary's
#: ``accuracy_metric``); ``mean_nds`` is a deprecated alias of it (same value), kept for one
#: release; ``accuracy_in_time`` scores late steps by the summary's ``accuracy_in_time_rule``.
SUMMARY_COLUMNS = ("lat_max_ms", "budget", "policy", "config", "mean_accuracy", "violations",
                   "violation_rate", "mean_latency_ms", "p95_latency_ms", "selection",
                   "mean_nds", "accuracy_in_time")  # fmt: skip


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    cols = list(SUMMARY_COLUMNS)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for row in rows:
            r = dict(row)
            r["selection"] = json.dumps(r["selection"], separators=(",", ":"))
            w.writerow({c: r.get(c, "") for c in cols})


def _print_summary(result) -> None:
    """Two tables that fit 100 columns: the paper's measure (its claims are on it), then the
    accuracy that arrives in time, for dynamic and the two reference static configurations."""
    # lazy: as in evaluate(): the evaluation and its plots double the start-up time.
    from common.adaptation.evaluation import (
        DYNAMIC,
        MIN_VIOLATIONS,
        nearest,
        reference_configs,
        static_name,
    )

    hi, lo = reference_configs(result)
    metric = result.profile.accuracy_metric.label
    lms = sorted({nearest(result.lat_max_ms, t) for t in (50, 100, 250)})
    bs = sorted({nearest(result.budgets, t) for t in (0.2, 0.5, 1.0)})
    cells = [(lm, b) for lm in lms for b in bs]
    names = (DYNAMIC, static_name(hi), static_name(lo))
    baselines = sorted({result.row(lm, b, MIN_VIOLATIONS).config or "" for lm, b in cells})
    head = (
        f"{result.trace.name}: {result.steps} decisions, profile {result.profile.name} ({metric})"
    )
    for measure, title in (
        ("mean_accuracy", f"{head}, {result.estimator}: mean accuracy (the paper's measure)"),
        ("accuracy_in_time", f"{head}: accuracy in time"),
    ):
        table = Table(title=title)
        for col in ("lat_max", "budget", "dynamic", "viol", hi, "viol", lo, "viol", "gain%"):
            table.add_column(col, justify="right")
        for lm, b in cells:
            rows = [result.row(lm, b, p) for p in names]
            m = result.row(lm, b, MIN_VIOLATIONS)
            dyn, base = getattr(rows[0], measure), getattr(m, measure)
            gain = f"{(dyn / base - 1) * 100:+.1f}" if base else "-"
            values = [v for r in rows for v in (getattr(r, measure), r.violations)]
            table.add_row(f"{lm:g}", f"{b:g}", *(_cell(v) for v in values), gain)
        table.caption = (
            "every step scores its configuration's accuracy, whatever its latency"
            if measure == "mean_accuracy"
            else f"within lat_max; {result.in_time_rule.describe()}"
        ) + (
            f"; viol: violations of {result.steps}; gain%: dynamic over the fewest-violations "
            f"static configuration ({', '.join(baselines)})"
        )
        console.print(table)


def _cell(v: float | int) -> str:
    return str(v) if isinstance(v, int) else f"{v:.3f}"
