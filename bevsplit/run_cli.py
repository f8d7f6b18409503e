"""``bevsplit demo`` (the three nodes on 127.0.0.1) and ``bevsplit report DIR``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from bevsplit.console import make_console


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def demo(
    duration: float = typer.Option(60.0, "--duration", help="Seconds the vehicle runs."),
    trace: Path | None = typer.Option(
        None,
        "--trace",
        help="Uplink trace (default: the paper's Porto statistics x --trace-scale).",
    ),
    trace_scale: float | None = typer.Option(
        None,
        "--trace-scale",
        help="Scale of the default synthetic trace (default: 1 with --profile paper, whose "
        "payloads are the paper's; else 4, for the nano model's megabyte frames).",
    ),
    budget: float = typer.Option(1.0, "--budget", help="Bandwidth budget fraction of the trace."),
    period_ms: float | None = typer.Option(
        None,
        "--period-ms",
        help="Camera cycle of the vehicle (default: 100 with --profile "
        "paper, the paper's 10 Hz; else 2000).",
    ),
    lat_max_ms: float | None = typer.Option(
        None, "--lat-max-ms", help="Latency bound (default: 100 with --profile paper; else 2000)."
    ),
    engine: str = typer.Option(
        "torch",
        "--engine",
        help="Compute engine of the cloud and the vehicle: torch (the model) or emulated (no "
        "model: the profile's stage times and sizes).",
    ),
    model: str = typer.Option("nano", "--model", help="Model configuration (torch engine)."),
    profile: str | None = typer.Option(
        None, "--profile", help="Profile (default: the vehicle's, nano-cpu)."
    ),
    estimator: str | None = typer.Option(
        None,
        "--estimator",
        help="Bandwidth estimator of the vehicle (default: last with "
        "--profile paper, at 10 Hz; else ewma).",
    ),
    loss: float = typer.Option(0.0, "--loss", help="Random uplink loss rate."),
    seed: int = typer.Option(0, "--seed", help="Seed of the trace, the scenes and the link."),
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Run folder."),
    priority: str = typer.Option(
        "auto",
        "--priority",
        help="Scheduling of the nodes: auto (realtime for the emulated engine, normal for "
        "torch), realtime (round robin, else niceness -10), nice (-10) or normal.",
    ),
) -> None:
    """Start cloud, link shaper and vehicle on 127.0.0.1, run, stop, report."""
    from bevsplit.demo import (
        ENGINES,
        demo_settings,
        run_demo,
        shaper_accuracy,
    )
    from common.reports.run_report import write_report

    if engine not in ENGINES:
        raise _fail(f"--engine {engine[:40]!r}: expected one of {', '.join(ENGINES)}")
    try:
        settings = demo_settings(
            duration_s=duration, out=out, trace=trace, trace_scale=trace_scale, budget=budget,
            period_ms=period_ms, lat_max_ms=lat_max_ms, model=model, profile=profile,
            estimator=estimator, loss=loss, seed=seed, engine=engine, priority=priority,
        )  # fmt: skip
    except ValueError as exc:
        raise _fail(str(exc)) from None
    console = make_console()
    try:
        summary = run_demo(settings, say=console.print)
    except (RuntimeError, ValueError, OSError) as exc:
        raise _fail(str(exc)) from None
    write_report(out, console)
    link = summary.pop("link", {})
    summary.pop("cloud", None)
    accuracy = shaper_accuracy(link)
    (out / "shaper_accuracy.json").write_text(json.dumps(accuracy, indent=2))
    console.print_json(json.dumps({k: v for k, v in summary.items() if k != "by_config"}))
    console.print(f"link shaper, uplink rate vs trace over busy seconds: {accuracy}")
    console.print(f"wrote {out}/ (telemetry.jsonl, summary.json, report.json, timeline.png, ...)")


def report(
    run_dir: Path = typer.Argument(
        ..., help="A vehicle run folder (telemetry.jsonl, summary.json)."
    ),
) -> None:
    """A run as a latency-breakdown table (report.json) and plots over time (timeline.png)."""
    from common.reports.run_report import RunReportError, write_report

    try:
        write_report(run_dir, make_console())
    except RunReportError as exc:
        raise _fail(str(exc)) from None
    typer.echo(f"wrote {run_dir}/report.json and {run_dir}/timeline.png")
