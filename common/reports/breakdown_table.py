"""The latency-breakdown table of a run, as two rich tables that fit 100 columns with every digit.

One table per side of the path, each a row per configuration: the vehicle and the link
(``frames``, ``viol``, ``lost``, ``backbone``, ``compress``, ``inference`` when a frame ran onboard,
``upload``, ``network``), then the cloud and the whole (``decomp``, ``head``, ``cpm``, ``e2e`` with
its spread ``sd``, ``pred``, ``|err|``, ``kB``). Times are means in ms over the delivered frames,
the unit in the captions and the abbreviations in a legend printed once under both. Numbers are
never cut: a value has one decimal below 10 000 and none above, so a cell stays within 6
characters up to 999 999 ms, and every column folds rather than truncates on a terminal narrower
than the table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from rich.console import Console
from rich.table import Table

#: Vehicle-and-link stages (``inference``: onboard frames only, shown when any ran onboard).
VEHICLE_STAGES = ("backbone", "compress", "inference", "upload", "network")
#: Cloud stages, with the short header each gets.
CLOUD_STAGES = (("decompress", "decomp"), ("head", "head"), ("cpm", "cpm"))

CAPTION = "ms, mean over delivered frames"
#: Printed once under the two tables (it wraps to the terminal's width).
LEGEND = (
    "compress = clip + quantize + compress; upload = the fragment train at the cloud; network = "
    "the rest of the round trip; decomp = decompress; sd = e2e's standard deviation; pred = the "
    "profile's Equation-4 latency at the estimated bandwidth; |err| = mean |e2e - pred|; kB = "
    "frame size"
)


def number(v: float | None) -> str:
    """A mean for the table: ``-`` when none, one decimal below 10 000, none above."""
    if v is None:
        return "-"
    return f"{v:.1f}" if abs(v) < 10_000 else f"{v:.0f}"


def _table(title: str, caption: str, columns: Sequence[str]) -> Table:
    table = Table(title=title, caption=caption, show_edge=False)
    for c in columns:
        table.add_column(c, justify="left" if c == "config" else "right", overflow="fold")
    return table


def breakdown_tables(rows: Sequence[Mapping[str, Any]], title: str) -> tuple[Table, Table]:
    """The two tables of :func:`common.reports.run_report.breakdown`'s rows."""
    stages = [s for s in VEHICLE_STAGES if s != "inference" or _any(rows, "inference_ms")]
    vehicle = _table(
        f"{title}: vehicle and link", CAPTION, ["config", "frames", "viol", "lost", *stages]
    )
    for r in rows:
        vehicle.add_row(
            str(r["config"]), str(r["frames"]), str(r["violations"]), str(r["lost"]),
            *(number(r[f"{s}_ms"]) for s in stages),
        )  # fmt: skip
    headers = [h for _, h in CLOUD_STAGES]
    cloud = _table(
        f"{title}: cloud and end to end",
        CAPTION,
        ["config", *headers, "e2e", "sd", "pred", "|err|", "kB"],
    )
    for r in rows:
        cloud.add_row(
            str(r["config"]),
            *(number(r[f"{s}_ms"]) for s, _ in CLOUD_STAGES),
            number(r["e2e_ms"]),
            number(r["e2e_std_ms"]),
            number(r["predicted_ms"]),
            number(r["mean_abs_prediction_error_ms"]),
            number(r["kbytes"]),
        )
    return vehicle, cloud


def print_breakdown(
    rows: Sequence[Mapping[str, Any]], title: str, console: Console | None = None
) -> None:
    console = console or Console()
    for table in breakdown_tables(rows, title):
        console.print(table)
    console.print(LEGEND, style="dim")


def _any(rows: Sequence[Mapping[str, Any]], key: str) -> bool:
    return any(r.get(key) is not None for r in rows)
