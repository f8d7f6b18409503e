"""``bevsplit demo`` (the three nodes on 127.0.0.1) and ``bevsplit report DIR``."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import typer

from bevsplit.console import make_console
from bevsplit.run_settings import DemoSettings, ReportSettings
from common.cli.errors import fail
from common.cli.options import node_command
from common.perception.device import parse_device, resolve_device


@node_command(DemoSettings, "demo")
def demo(settings: DemoSettings) -> None:
    """Start cloud, link shaper and vehicle on 127.0.0.1, run, stop, report."""
    s = settings
    engine, out, record, viewer = s.engine, s.out, s.record, s.viewer
    # lazy: loads ZeroMQ, which --help need not wait for.
    from bevsplit.demo import ENGINES, demo_settings, run_demo, shaper_accuracy
    from common.reports.progress import ProgressPrinter, live_output
    from common.reports.run_timeline import write_report
    from common.reports.summary_text import summary_lines

    if engine not in ENGINES:
        fail(f"--engine {engine[:40]!r}: expected one of {', '.join(ENGINES)}")
    try:  # checked before any node starts (model engines: that the device is there)
        devices = [check_device(d, o, engine) for d, o in
                   ((s.vehicle_device, "--vehicle-device"), (s.cloud_device, "--cloud-device"))]  # fmt: skip
        nodes = demo_settings(
            duration_s=s.duration, out=out, trace=s.trace, trace_scale=s.trace_scale,
            budget=s.budget, period_ms=s.period_ms, lat_max_ms=s.lat_max_ms, model=s.model,
            checkpoint=s.checkpoint, profile=s.profile, estimator=s.estimator,
            accuracy_tolerance=s.accuracy_tolerance, loss=s.loss, seed=s.seed, engine=engine,
            priority=s.priority, data_plane=s.data_plane, source=s.source, dataroot=s.dataroot,
            vehicle_device=devices[0], cloud_device=devices[1], record=record, viewer=viewer,
        )  # fmt: skip
        # lazy: loads torch, which --help need not wait for.
        from common.world.source import check_source

        check_source(s.source, s.dataroot)
    except ValueError as exc:
        fail(str(exc))
    # lazy: loads torch, which --help need not wait for.
    from common.cli.recording import check_recording, recording_path

    if record is not None:  # the exporter's packages and the file, before any node starts
        check_recording(record, recording_path(out, record), f"--record {record}")
    if viewer is not None:
        check_recording("rerun", out / "telemetry.jsonl", f"--viewer {viewer}")
    if viewer == "rerun" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        fail(
            "--viewer rerun spawns the native viewer, which needs a display (DISPLAY or "
            "WAYLAND_DISPLAY is not set): use --viewer rerun-web and open its address in a browser"
        )
    console = make_console()
    stream = console.file
    progress = ProgressPrinter(stream, live_output(stream), width=min(console.width, 140) - 1)
    viewers: list = []  # the Rerun viewer (--viewer): kept, with its server, after the run
    try:
        summary = run_demo(nodes, say=console.print, progress=progress, viewers=viewers)
    except (RuntimeError, ValueError, OSError) as exc:
        fail(str(exc))
    write_report(out, console)
    pictures = _frame_pictures(out)
    link = summary.pop("link", {})
    summary.pop("cloud", None)
    accuracy = shaper_accuracy(link)
    (out / "shaper_accuracy.json").write_text(json.dumps(accuracy, indent=2))
    if s.as_json:
        console.print_json(json.dumps(summary))
    files = ("summary.json", "telemetry.jsonl", "report.json", "timeline.png", *pictures,
             "link.json", "cloud.json", "shaper_accuracy.json", "*.log",
             *((recording_path(out, record).name, "cpm.jsonl") if record else ()))  # fmt: skip
    lines = summary_lines(
        summary, out, files, extra=[("link", _shaper_text(accuracy))], width=min(console.width, 100)
    )
    console.print("\n".join(lines), markup=False, highlight=False, soft_wrap=True)
    if viewer == "rerun-web" and viewers:
        _serve_until_interrupted(console, viewers[0].url)


def _serve_until_interrupted(console, url: str | None) -> None:
    """The web viewer lives in this process: keep it up until Ctrl-C."""
    console.print(f"the web viewer keeps serving the run at {url} until Ctrl-C", markup=False)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def _frame_pictures(run_dir: Path) -> tuple[str, ...]:
    """The picture of what the cameras saw in the run's last delivered frame (when it has ground
    truth); its names."""
    # lazy: loads torch, which --help need not wait for.
    from common.datasets.nuscenes import NuScenesSourceError
    from common.reports.frames import draw_run_frames, run_frames

    if not run_frames(run_dir):
        return ()
    try:
        return tuple(p.name for p in draw_run_frames(run_dir))
    except NuScenesSourceError as exc:
        typer.echo(f"demo: no frame picture: {exc}", err=True)
        return ()


def _shaper_text(acc: dict) -> str:
    """The link shaper's uplink rate against the trace, in one line."""
    n = acc.get("seconds_compared") or 0
    if not n:
        return "shaper: no second busy enough to compare its rate with the trace"
    return (
        f"shaper rate vs trace over {n} busy seconds: mean error "
        f"{acc['mean_rel_error'] * 100:.1f} %, max {acc['max_rel_error'] * 100:.1f} %, "
        f"{acc['within_3pct'] * 100:.0f} % within 3 %"
    )


def check_device(text: str, option: str, engine: str) -> str:
    """The device's canonical name; with a model engine (not ``emulated``), checked against this
    machine."""
    if engine != "emulated":
        resolve_device(text, option)
    return parse_device(text, option)


@node_command(ReportSettings, "report")
def report(
    settings: ReportSettings,
    run_dir: Path = typer.Argument(
        ...,
        help="A vehicle run folder (telemetry.jsonl, summary.json), or a folder of them "
        "(a simulation's vehicle-<id>/ folders: each is reported).",
    ),
) -> None:
    """A run as a latency-breakdown table (report.json) and plots over time (timeline.png)."""
    frames, mcap, rerun = settings.frames, settings.mcap, settings.rerun
    # lazy: loads torch, which --help need not wait for.
    from common.cli.recording import MCAP_FILE, check_recording

    if mcap:
        check_recording("mcap", run_dir / MCAP_FILE, "--mcap")
    if rerun is not None:
        check_recording("rerun", rerun, "--rerun")
    wanted: list[int] | None = None
    if frames is not None:
        try:
            wanted = [int(x) for x in frames.split(",") if x.strip()]
        except ValueError:
            fail(f"--frames takes comma-separated frame numbers, got {frames[:40]!r}")
    # lazy: loads torch, which --help need not wait for.
    from common.datasets.nuscenes import NuScenesSourceError
    from common.reports.frames import draw_run_frames
    from common.reports.run_report import RunReportError, accuracy_text, run_folders
    from common.reports.run_timeline import write_report

    console = make_console()
    try:
        folders = run_folders(run_dir)
        for folder in folders:
            try:
                report = write_report(folder, console)
            except (TypeError, KeyError, AttributeError, IndexError, ArithmeticError) as exc:
                # The checks cover what the vehicle writes; anything else in a file handed over
                # is still one line, naming the folder.
                fail(f"{folder}: cannot report this run: {type(exc).__name__}: {str(exc)[:120]}")
            except OSError as exc:
                fail(f"{folder}: cannot write the report: {exc.strerror or exc}")
            if acc := accuracy_text(report["summary"]):
                console.print(acc, markup=False, highlight=False)
            typer.echo(f"wrote {folder}/report.json and {folder}/timeline.png")
            if wanted is not None:
                for path in draw_run_frames(folder, wanted):
                    typer.echo(f"wrote {path}")
            if mcap:
                _write_mcap(folder)
            if rerun is not None:
                _write_rerun(folder, rerun if len(folders) == 1 else _per_folder(rerun, folder))
    except (RunReportError, NuScenesSourceError, ValueError) as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"cannot write: {exc.filename}: {exc.strerror or exc}")


def _per_folder(path: Path, folder: Path) -> Path:
    return path.with_name(f"{path.stem}-{folder.name}{path.suffix or '.rrd'}")


def _write_mcap(folder: Path) -> None:
    # Lazy: the exporters' packages are the optional viz extra (checked before the report).
    from common.cli.recording import MCAP_FILE, mcap_line
    from common.reports.mcap_export import export_mcap
    from common.reports.run_content import RunReader

    typer.echo(mcap_line(export_mcap(RunReader(folder), folder / MCAP_FILE)))


def _write_rerun(folder: Path, path: Path) -> None:
    # lazy: loads Pillow, Rerun, torch, which --help need not wait for.
    from common.cli.recording import rerun_line
    from common.reports.rerun_export import export_rerun
    from common.reports.run_content import RunReader

    typer.echo(rerun_line(export_rerun(RunReader(folder), path)))
