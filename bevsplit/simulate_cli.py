"""``bevsplit simulate``: the live system's cores on virtual time (:mod:`bevsplit.simulation`)."""

from __future__ import annotations

from bevsplit.console import make_console
from bevsplit.simulation_settings import SimSettings
from common.cli.errors import fail
from common.cli.options import node_command
from common.cli.recording import check_recording, record_run, recording_path


@node_command(SimSettings, "simulate")
def simulate(settings: SimSettings) -> None:
    """Simulate vehicles, links and a cloud on virtual time (emulated engine); write a run folder
    as a live run does (telemetry.jsonl, summary.json, report.json, timeline.png).

    Every option is also an environment variable, named in its help (BEVSPLIT_SIMULATE_ + the
    field name); flags win, and an unknown BEVSPLIT_SIMULATE_* variable is refused."""
    # Lazy: the simulation imports the CPM and pipeline modules (torch), which --help need not wait for.
    from bevsplit.simulation import loop_note, run_simulation, uplink_trace
    from common.adaptation.profile import ProfileError
    from common.reports.run_timeline import write_report
    from common.reports.summary_text import summary_lines

    s = settings
    if s.record:  # the exporter's packages and the file, before the run starts
        check_recording(s.record, recording_path(s.out, s.record), f"--record {s.record}")
    console = make_console()
    try:
        note = loop_note(s, uplink_trace(s))
        if note is not None:
            console.print(note, markup=False, highlight=False)
        summary = run_simulation(s)
    except (ProfileError, ValueError, OSError) as exc:
        fail(str(exc), "simulate")
    except (TypeError, KeyError, AttributeError, IndexError, ArithmeticError) as exc:
        # An input (a trace, a profile) the checks let through: still one line.
        fail(f"cannot simulate: {type(exc).__name__}: {str(exc)[:120]}", "simulate")
    out = s.out
    folders = [out] if s.vehicles == 1 else [out / f"vehicle-{i}" for i in range(1, s.vehicles + 1)]
    for folder in folders:
        write_report(folder, console)
        if s.record:
            record_run(folder, s.record)
    summary.pop("cloud", None)
    files = (
        ("summary.json", "cloud.json", "trace.csv")
        + (
            ("telemetry.jsonl", "report.json", "timeline.png")
            if s.vehicles == 1
            else ("vehicle-*/",)
        )
        + ((recording_path(out, s.record).name,) if s.record and s.vehicles == 1 else ())
    )
    lines = summary_lines(summary, out, files, width=min(console.width, 100))
    console.print("\n".join(lines), markup=False, highlight=False, soft_wrap=True)
