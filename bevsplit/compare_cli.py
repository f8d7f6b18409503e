"""``bevsplit compare RUN_DIR``: a live run beside its simulation (:mod:`bevsplit.compare`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from bevsplit.compare_model import OVERHEAD_MODELS
from bevsplit.console import make_console
from bevsplit.runner import RunnerError, make_runner
from bevsplit.tool_settings import CompareSettings
from common.adaptation.profile import ProfileError
from common.adaptation.traces import TraceError
from common.cli.errors import fail
from common.cli.options import node_command

#: Who a refused input's line names.
WHO = "compare"


@node_command(CompareSettings, WHO)
def compare(
    settings: CompareSettings,
    run_dir: Path = typer.Argument(..., help="A live run folder (bevsplit demo's --out)."),
) -> None:
    """Re-run a live run in the simulator (same trace, start offset, settings, profile,
    estimator, seed) and print both side by side, with the seeds' spread of each figure and
    whether the selection target holds; simulated runs go to RUN_DIR/compare/."""
    # Lazy: the simulation imports the CPM and pipeline modules (torch), which --help need not wait for.
    from bevsplit.compare import ENGINE_PROFILES, CompareError, compare_run, print_comparison

    s = settings
    seeds, jobs, json_out, engine_profile = s.seeds, s.jobs, s.json_out, s.engine_profile
    share_slack_pts, overhead_model = s.share_slack, s.overhead_model
    if seeds < 1 or seeds > 1000:
        fail(f"--seeds must be 1 to 1000, got {seeds}", WHO)
    if not 0 <= share_slack_pts <= 100:  # NaN fails too
        fail(f"--share-slack must be 0 to 100 points, got {share_slack_pts}", WHO)
    if engine_profile not in ENGINE_PROFILES:
        fail(
            f"--engine-profile {engine_profile[:40]!r}: expected one of {', '.join(ENGINE_PROFILES)}",
            WHO,
        )
    if overhead_model not in OVERHEAD_MODELS:
        fail(
            f"--overhead-model {overhead_model[:40]!r}: expected one of {', '.join(OVERHEAD_MODELS)}",
            WHO,
        )
    if json_out is not None and not json_out.parent.is_dir():
        fail(f"--json {json_out}: no folder {json_out.parent}", WHO)
    if not 1 <= jobs <= 64:
        fail(f"--jobs must be 1 to 64, got {jobs}", WHO)
    console = make_console()
    try:
        runner = make_runner(jobs, s.ray)
        try:
            result = compare_run(
                run_dir, seeds=seeds, engine_profile=engine_profile, overhead=s.overhead,
                overhead_model=overhead_model, share_slack=share_slack_pts / 100,
                say=console.print, runner=runner,
            )  # fmt: skip
        finally:
            runner.close()
    except (CompareError, ProfileError, TraceError, ValueError, OSError, RunnerError) as exc:
        fail(str(exc), WHO)
    except (TypeError, KeyError, AttributeError, IndexError, ArithmeticError) as exc:
        # A run folder's files hold what the checks do not cover: still one line.
        fail(f"{run_dir}: cannot compare this run: {type(exc).__name__}: {str(exc)[:120]}", WHO)
    print_comparison(result, console)
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2) + "\n")
        console.print(f"wrote {json_out}")
