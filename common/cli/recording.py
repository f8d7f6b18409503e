"""``--record mcap`` (vehicle run, simulate, demo) and ``report --mcap / --rerun``: the checks
before a run and the export after it.

Recording does not touch the live loop: while a vehicle runs with ``--record``, it only appends
each reply's CPM bytes to ``cpm.jsonl`` (bounded by :data:`MAX_CPM_LOG_BYTES`); the MCAP file is
written from the run folder once the run has ended (:func:`record_run`), by the same exporter as
``bevsplit report RUN --mcap``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import typer

from common.cli.files import check_output, fail
from common.reports.run_content import MAX_CPM_LOG_BYTES  # noqa: F401 (named in the doc)

#: The formats of ``--record``.
RECORD_FORMATS = ("mcap",)
#: What each exporter needs: (module, the registry package that provides it).
REQUIREMENTS: dict[str, tuple[tuple[str, str], ...]] = {
    "mcap": (
        ("mcap", "mcap"),
        ("mcap_protobuf", "mcap-protobuf-support"),
        ("foxglove_schemas_protobuf", "foxglove-schemas-protobuf"),
    ),
    "rerun": (("rerun", "rerun-sdk"),),
}
MCAP_FILE = "run.mcap"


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


def record_run(run_dir: Path, kind: str = "mcap", say=typer.echo) -> Path:
    """Write ``run_dir``'s recording (``run.mcap``) from the run folder; says what it wrote."""
    path = Path(run_dir) / MCAP_FILE
    # Lazy: the exporter's packages are an optional extra (checked by check_recording).
    from common.reports.mcap_export import export_mcap
    from common.reports.run_content import RunReader

    try:
        stats = export_mcap(RunReader(run_dir), path)
    except OSError as exc:
        fail(f"--record {kind} {path}: cannot write: {exc.strerror or exc}")
    except ValueError as exc:  # RunReportError: a malformed run folder, named with its line
        fail(str(exc))
    say(mcap_line(stats))
    return path


def mcap_line(stats) -> str:
    """``wrote RUN/run.mcap: 12 frames, 216 messages on 18 channels`` (and why no images)."""
    n = sum(stats.messages.values())
    line = (
        f"wrote {stats.path}: {stats.frames} frames, {n} messages on {len(stats.messages)} channels"
    )
    if stats.images_note:
        line += f"; {stats.images_note}"
    return line
