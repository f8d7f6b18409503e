"""``bevsplit simulate``: the live system's cores on virtual time (:mod:`bevsplit.simulation`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from bevsplit.console import make_console

ESTIMATORS = ("oracle", "last", "ewma", "harmonic", "conservative")


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def simulate(
    duration: float = typer.Option(30.0, "--duration", help="Simulated seconds each vehicle runs."),
    profile: str = typer.Option(
        "paper", "--profile", help="Profile the emulated engine runs (name or JSON file)."
    ),
    trace: Path | None = typer.Option(
        None,
        "--trace",
        help="Uplink trace (default: the paper's Porto statistics x --trace-scale).",
    ),
    trace_scale: float | None = typer.Option(
        None,
        "--trace-scale",
        help="Scale of the default synthetic trace (default: 1 with --profile paper, else 4, "
        "as the demo).",
    ),
    budget: float = typer.Option(1.0, "--budget", help="Bandwidth budget fraction of the trace."),
    period_ms: float = typer.Option(100.0, "--period-ms", help="Camera cycle of the vehicles."),
    lat_max_ms: float = typer.Option(100.0, "--lat-max-ms", help="Latency bound."),
    estimator: str = typer.Option("ewma", "--estimator", help="Bandwidth estimator."),
    mode: str = typer.Option("adaptive", "--mode", help="adaptive or static (with --split)."),
    split: int | None = typer.Option(None, "--split", help="Static mode: the split."),
    precision: str = typer.Option("fp16", "--precision", help="Static mode: the precision."),
    vehicles: int = typer.Option(1, "--vehicles", help="Vehicles, each with its own link."),
    workers: int = typer.Option(1, "--workers", help="The cloud's compute slots."),
    up_delay_ms: float = typer.Option(5.0, "--up-delay-ms", help="Uplink base delay."),
    up_jitter_ms: float = typer.Option(0.0, "--up-jitter-ms", help="Uplink jitter (uniform)."),
    loss: float = typer.Option(0.0, "--loss", help="Random uplink loss rate."),
    queue_bytes: int = typer.Option(
        64 << 20, "--queue-bytes", help="Drop-tail queue limit of each link direction, bytes."
    ),
    down_mbps: float = typer.Option(50.0, "--down-mbps", help="Downlink rate."),
    down_delay_ms: float = typer.Option(5.0, "--down-delay-ms", help="Downlink base delay."),
    down_jitter_ms: float = typer.Option(0.0, "--down-jitter-ms", help="Downlink jitter."),
    down_loss: float = typer.Option(0.0, "--down-loss", help="Random downlink loss rate."),
    seed: int = typer.Option(0, "--seed", help="Seed of the trace, the stage times and the links."),
    out: Path = typer.Option(Path("runs/simulate"), "--out", help="Run folder."),
) -> None:
    """Simulate vehicles, links and a cloud on virtual time (emulated engine); write a run folder
    as a live run does (telemetry.jsonl, summary.json, report.json, timeline.png)."""
    from bevsplit.demo import default_trace_scale
    from bevsplit.simulation import SimSettings, run_simulation
    from common.adaptation.profile import ProfileError
    from common.reports.run_report import write_report

    if estimator not in ESTIMATORS:
        raise _fail(f"--estimator {estimator[:40]!r}: expected one of {', '.join(ESTIMATORS)}")
    if mode not in ("adaptive", "static"):
        raise _fail(f"--mode {mode[:40]!r}: expected adaptive or static")
    console = make_console()
    try:
        settings = SimSettings(
            out=out, profile=profile, trace=trace,
            trace_scale=default_trace_scale(profile) if trace_scale is None else trace_scale,
            budget=budget, period_ms=period_ms, lat_max_ms=lat_max_ms, estimator=estimator,
            mode=mode, split=split, precision=precision, duration_s=duration, vehicles=vehicles,
            workers=workers, up_delay_ms=up_delay_ms, up_jitter_ms=up_jitter_ms, loss=loss,
            queue_bytes=queue_bytes, down_mbps=down_mbps, down_delay_ms=down_delay_ms,
            down_jitter_ms=down_jitter_ms, down_loss=down_loss, seed=seed,
        )  # fmt: skip
        summary = run_simulation(settings)
    except (ProfileError, ValueError, OSError) as exc:
        raise _fail(str(exc)) from None
    folders = [out] if vehicles == 1 else [out / f"vehicle-{i}" for i in range(1, vehicles + 1)]
    for folder in folders:
        write_report(folder, console)
    summary.pop("cloud", None)
    brief = {
        k: v
        for k, v in summary.items()
        if k not in ("by_config", "node", "estimates", "settings", "by_vehicle")
    }
    console.print_json(json.dumps(brief))
    console.print(f"wrote {out}/ (telemetry.jsonl, summary.json, report.json, timeline.png, ...)")
