"""``bevsplit profile``: measure the (split, precision) table; ``bevsplit profile show``."""

from __future__ import annotations

import typer

from bevsplit.console import make_console
from bevsplit.profile_settings import ProfileCommandSettings, ProfileShowSettings
from common.adaptation.profile import ProfileError, load_profile
from common.cli.errors import fail
from common.cli.files import check_output, writing
from common.cli.options import node_command

app = typer.Typer(
    name="profile",
    help="Measure a profile on this machine, or show one (bevsplit profile show FILE).",
    invoke_without_command=True,
    add_completion=False,
)


@app.callback()
@node_command(ProfileCommandSettings, "profile")
def profile(settings: ProfileCommandSettings, ctx: typer.Context) -> None:
    """Run the real pipeline per configuration and write a profile (see README, Profiler)."""
    if ctx.invoked_subcommand is not None:
        return
    s = settings
    out, model, clip = s.out, s.model, s.clip
    if out is None:
        fail("--out FILE is required")
    check_output(out, "--out")
    # lazy: rich's progress and the profiler take a few tenths of a second to import (on this
    # loaded 2-core VM), which --help need not wait for.
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    # lazy: loads torch, which --help need not wait for.
    from common.perception.model import MODEL_NAMES
    from common.profiling.profiler import ProfilerError, ProfileSettings, parse_splits, run_profile
    from common.reports.profile_report import print_table

    if model not in MODEL_NAMES:
        fail(f"--model must be one of {', '.join(MODEL_NAMES)}, got {model!r}")
    try:
        clip_pct = (
            None if clip.strip().lower() == "off" else tuple(float(v) for v in clip.split(","))
        )
        if clip_pct is not None and len(clip_pct) != 2:
            raise ValueError
    except ValueError:
        fail(f"--clip: expected LOW,HIGH or off, got {clip!r}")
    console = make_console()
    try:
        split_list = parse_splits(s.splits, 10_000)  # range checked against the model later
        profiler_settings = ProfileSettings(
            model=model,
            checkpoint=str(s.checkpoint) if s.checkpoint else None,
            trust_checkpoint=s.trust_checkpoint,
            splits=tuple(split_list),
            precisions=tuple(p.strip() for p in s.precisions.split(",") if p.strip()),
            codec=s.codec,
            level=s.level,
            clip=clip_pct,  # type: ignore[arg-type]
            frames=s.frames,
            warmup=s.warmup,
            threads=s.threads,
            device=s.device,
            source={"synthetic": "noise"}.get(s.data, s.data) if s.data else s.source,
            dataroot=str(s.dataroot) if s.dataroot else None,
            data_split=s.data_split,
            accuracy=s.accuracy,
            samples=s.samples,
            bootstrap=s.bootstrap,
            seed=s.seed,
            datagram_bytes=s.datagram_bytes,
            engine=s.engine,
            cloud_engine=s.cloud_engine,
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

            result = run_profile(
                profiler_settings, out, resume=s.resume, name=s.name, progress=start
            )
    except (ProfilerError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    print_table(result, console)
    console.print(f"wrote {out}")


@app.command("show")
@node_command(ProfileShowSettings, "profile show")
def show(
    settings: ProfileShowSettings,
    path: str = typer.Argument(..., help="Profile JSON file or built-in profile name."),
) -> None:
    """A profile as a latency-breakdown table (and optionally a plot)."""
    plot = settings.plot
    # Lazy: the report imports matplotlib, which `--help` should not wait for.
    from common.reports.profile_report import plot_profile, print_table

    if plot is not None:
        check_output(plot, "--plot")
    try:
        prof = load_profile(path)
    except ProfileError as exc:
        fail(str(exc))
    print_table(prof, make_console())
    if plot is not None:
        with writing(plot, "--plot"):
            plot_profile(prof, plot)
        typer.echo(f"wrote {plot}")
