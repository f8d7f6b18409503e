"""``--record mcap|rerun`` (vehicle run, simulate, demo) and ``report --mcap / --rerun``: the
checks before a run and the export after it.

Recording does not touch the live loop: while a vehicle runs with ``--record``, it only appends
each reply's CPM bytes to ``cpm.jsonl`` (bounded by :data:`common.reports.run_content.MAX_CPM_LOG_BYTES`); the recording
(``run.mcap``, ``run.rrd``) is written from the run folder once the run has ended
(:func:`record_run`), by the same exporters as ``bevsplit report RUN --mcap / --rerun``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import typer

from common.cli.errors import fail
from common.cli.files import check_output

#: The formats of ``--record`` and the file each writes into the run folder.
RECORD_FILES = {"mcap": "run.mcap", "rerun": "run.rrd"}
RECORD_FORMATS = tuple(RECORD_FILES)
#: What each exporter needs: (module, the registry package that provides it).
REQUIREMENTS: dict[str, tuple[tuple[str, str], ...]] = {
    "mcap": (
        ("mcap", "mcap"),
        ("mcap_protobuf", "mcap-protobuf-support"),
        ("foxglove_schemas_protobuf", "foxglove-schemas-protobuf"),
    ),
    "rerun": (("rerun", "rerun-sdk"),),
}
MCAP_FILE = RECORD_FILES["mcap"]


def missing_package(kind: str) -> str | None:
    """The registry package ``kind``'s exporter needs and this environment lacks (None: none)."""
    for module, package in REQUIREMENTS[kind]:
        if importlib.util.find_spec(module) is None:
            return package
    return None


def check_recording(kind: str, path: Path, option: str) -> Path:
    """Before the run: the exporter's packages are installed and ``path`` can be written; else
    one line and exit 2."""
    package = missing_package(kind)
    if package is not None:
        fail(
            f"{option} needs the package {package}, which is not installed: "
            'pip install -e ".[viz]" (or pip install ' + package + ")"
        )
    return check_output(path, option)


def recording_path(run_dir: Path, kind: str) -> Path:
    """Where ``--record KIND`` writes the run's recording."""
    return Path(run_dir) / RECORD_FILES[kind]


def record_run(run_dir: Path, kind: str = "mcap", say=typer.echo) -> Path:
    """Write ``run_dir``'s recording (``run.mcap`` or ``run.rrd``) from the run folder; says what
    it wrote."""
    path = recording_path(run_dir, kind)
    # Lazy: the exporters' packages are an optional extra (checked by check_recording).
    from common.reports.run_content import RunReader

    try:
        if kind == "mcap":
            from common.reports.mcap_export import export_mcap

            say(mcap_line(export_mcap(RunReader(run_dir), path)))
        else:
            from common.reports.rerun_export import export_rerun

            say(rerun_line(export_rerun(RunReader(run_dir), path)))
    except OSError as exc:
        fail(f"--record {kind} {path}: cannot write: {exc.strerror or exc}")
    except ValueError as exc:  # RunReportError: a malformed run folder, named with its line
        fail(str(exc))
    return path


def rerun_line(stats) -> str:
    """``wrote FILE.rrd: 12 frames (open it with `rerun FILE.rrd`)`` (and why no images)."""
    note = f"; {stats.images_note}" if stats.images_note else ""
    return f"wrote {stats.path}: {stats.frames} frames (open it with `rerun {stats.path}`){note}"


def mcap_line(stats) -> str:
    """``wrote RUN/run.mcap: 12 frames, 216 messages on 18 channels`` (and why no images)."""
    n = sum(stats.messages.values())
    k = len(stats.messages)
    line = f"wrote {stats.path}: {stats.frames} frames, {n} messages on {k} channel" + "s" * (
        k != 1
    )
    if stats.images_note:
        line += f"; {stats.images_note}"
    return line
