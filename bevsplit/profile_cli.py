"""``bevsplit profile``: measure the (split, precision) table; ``bevsplit profile show``."""

from __future__ import annotations

from pathlib import Path

import typer

from bevsplit.console import make_console
from common.adaptation.profile import ProfileError, load_profile
from common.cli.files import check_output, writing
from common.perception.device import DEVICE_HELP

app = typer.Typer(
    name="profile",
    help="Measure a profile on this machine, or show one (bevsplit profile show FILE).",
    invoke_without_command=True,
    add_completion=False,
)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


@app.callback()
def profile(
    ctx: typer.Context,
    model: str = typer.Option(
        "nano", "--model", help="Model configuration: test, micro, nano, tiny, small, base."
    ),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="Official BEVFormer checkpoint (.pth)."
    ),
    trust_checkpoint: bool = typer.Option(
        False,
        "--trust-checkpoint",
        help="Unpickle --checkpoint fully when safe (weights-only) loading refuses it: trusted "
        "files only.",
    ),
    splits: str = typer.Option("1-5", "--splits", help="Splits to profile, e.g. 1-5,8,12."),
    precisions: str = typer.Option(
        "fp32,fp16,fp8", "--precisions", help="Comma-separated precisions."
    ),
    codec: str = typer.Option(
        "zstd",
        "--codec",
        help="Lossless codec: zstd (the vehicle's default), zlib (the paper's), lz4, none.",
    ),
    level: int | None = typer.Option(None, "--level", help="Codec level (default: the codec's)."),
    clip: str = typer.Option("10,90", "--clip", help="Clip percentiles LOW,HIGH, or 'off'."),
    frames: int = typer.Option(5, "--frames", help="Measured frames per configuration."),
    warmup: int = typer.Option(
        1, "--warmup", help="Warm-up frames per configuration (not recorded)."
    ),
    threads: int = typer.Option(1, "--threads", help="torch threads."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    engine: str = typer.Option(
        "torch", "--engine", help="Compute engine of the vehicle part: torch, onnx, torch-compiled."
    ),
    cloud_engine: str | None = typer.Option(
        None, "--cloud-engine", help="Compute engine of the cloud part (default: --engine's)."
    ),
    source: str = typer.Option(
        "world",
        "--source",
        help="Camera frames: world (the default world, rendered once and cached, or --dataroot), "
        "noise, or nuscenes (--dataroot).",
    ),
    data: str | None = typer.Option(
        None, "--data", hidden=True, help="Old name of --source (synthetic = noise)."
    ),
    dataroot: Path | None = typer.Option(
        None, "--dataroot", help="Dataroot of --source world (a rendered world) or nuscenes."
    ),
    data_split: str | None = typer.Option(
        None,
        "--split",
        help="Scenes of the dataroot (e.g. world_val: the held-out scenes); default all.",
    ),
    accuracy: str = typer.Option(
        "auto",
        "--accuracy",
        help="proxy (box agreement with the unsplit model), nds (NDS against ground truth: needs "
        "--checkpoint and world or nuscenes frames), or auto (nds when it can).",
    ),
    samples: int | None = typer.Option(
        None, "--samples", help="Frames each configuration's NDS is scored on (default: --frames)."
    ),
    bootstrap: int = typer.Option(
        50, "--bootstrap", help="Resamples for the NDS's standard error."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic inputs."),
    datagram_bytes: int = typer.Option(
        1400,
        "--datagram-bytes",
        help="Datagram size the payloads' wire bits assume (the vehicle's --datagram-size).",
    ),
    out: Path | None = typer.Option(None, "--out", help="Profile JSON to write."),
    name: str | None = typer.Option(
        None, "--name", help="Profile name (default: the file's stem)."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue an interrupted run (OUT.partial.json)."
    ),
) -> None:
    """Run the real pipeline per configuration and write a profile (see README, Profiler)."""
    if ctx.invoked_subcommand is not None:
        return
    if out is None:
        raise _fail("--out FILE is required")
    check_output(out, "--out")
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from common.perception.model import MODEL_NAMES
    from common.profiling.profiler import ProfilerError, ProfileSettings, run_profile
    from common.reports.profile_report import print_table

    if model not in MODEL_NAMES:
        raise _fail(f"--model must be one of {', '.join(MODEL_NAMES)}, got {model!r}")
    try:
        clip_pct = (
            None if clip.strip().lower() == "off" else tuple(float(v) for v in clip.split(","))
        )
        if clip_pct is not None and len(clip_pct) != 2:
            raise ValueError
    except ValueError:
        raise _fail(f"--clip: expected LOW,HIGH or off, got {clip!r}") from None
    console = make_console()
    try:
        from common.profiling.profiler import parse_splits

        split_list = parse_splits(splits, 10_000)  # range checked against the model later
        settings = ProfileSettings(
            model=model,
            checkpoint=str(checkpoint) if checkpoint else None,
            trust_checkpoint=trust_checkpoint,
            splits=tuple(split_list),
            precisions=tuple(p.strip() for p in precisions.split(",") if p.strip()),
            codec=codec,
            level=level,
            clip=clip_pct,  # type: ignore[arg-type]
            frames=frames,
            warmup=warmup,
            threads=threads,
            device=device,
            source={"synthetic": "noise"}.get(data, data) if data else source,
            dataroot=str(dataroot) if dataroot else None,
            data_split=data_split,
            accuracy=accuracy,
            samples=samples,
            bootstrap=bootstrap,
            seed=seed,
            datagram_bytes=datagram_bytes,
            engine=engine,
            cloud_engine=cloud_engine,
        )
        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        ) as prog:

            def start(total: int):
                task = prog.add_task("profiling frames", total=total)
                return lambda: prog.advance(task)

            result = run_profile(settings, out, resume=resume, name=name, progress=start)
    except (ProfilerError, ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    print_table(result, console)
    console.print(f"wrote {out}")


@app.command("show")
def show(
    path: str = typer.Argument(..., help="Profile JSON file or built-in profile name."),
    plot: Path | None = typer.Option(None, "--plot", help="Also write a Figure-4-like plot (PNG)."),
) -> None:
    """A profile as a latency-breakdown table (and optionally a plot)."""
    # Lazy: the report imports matplotlib, which `--help` should not wait for.
    from common.reports.profile_report import plot_profile, print_table

    if plot is not None:
        check_output(plot, "--plot")
    try:
        prof = load_profile(path)
    except ProfileError as exc:
        raise _fail(str(exc)) from None
    print_table(prof, make_console())
    if plot is not None:
        with writing(plot, "--plot"):
            plot_profile(prof, plot)
        typer.echo(f"wrote {plot}")
