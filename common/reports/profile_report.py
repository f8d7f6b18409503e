"""A profile as a table like the paper's latency-breakdown table, and a plot like its Figure 4.

The table groups the components as the paper does: ``backbone`` and everything else on the vehicle
(``compress``: clip, quantize, compress), the measured uplink and downlink times where the profile has
them, ``decompress`` and everything else in the cloud (``head``: the rest of the model and the CPM),
then the sum, the payload per frame, the bandwidth it needs at the profile's perception rate and the
accuracy in the profile's metric. Means in ms; spreads are in the JSON.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
from rich.console import Console
from rich.table import Table

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt

from common.adaptation.keys import PRECISIONS
from common.adaptation.profile import ConfigProfile, Profile


def _sum(c: ConfigProfile, stage: str, names: set[str] | None, include: bool) -> float | None:
    comps = [
        x
        for x in c.components
        if x.stage == stage and (names is None or (x.name in names) == include)
    ]
    return sum(x.mean_ms for x in comps) if comps else None


def table_rows(profile: Profile) -> tuple[list[str], list[list[str]]]:
    metric = profile.accuracy_metric.label
    header = ["config", "backbone", "compress", "V2C", "C2V", "decompress", "head",
              "total", "payload kB", f"Mbit/s@{profile.rate_hz:g}Hz", metric]  # fmt: skip
    rows = []
    for c in profile.configs:
        parts = [
            _sum(c, "local", {"backbone", "inference"}, True),
            _sum(c, "local", {"backbone", "inference"}, False),
            _sum(c, "uplink", None, True),
            _sum(c, "downlink", None, True),
            _sum(c, "cloud", {"decompression"}, True),
            _sum(c, "cloud", {"decompression"}, False),
        ]
        total = sum(v for v in parts if v is not None)
        rows.append(
            [str(c.key) + ("" if c.enabled else " (off)")]
            + ["-" if v is None else f"{v:.1f}" for v in parts]
            + [
                f"{total:.1f}",
                f"{c.payload_bits / 8e3:.1f}",
                f"{c.payload_bits * profile.rate_hz / 1e6:.2f}",
                f"{c.accuracy:.3f}",
            ]
        )
    return header, rows


def print_table(profile: Profile, console=None) -> None:
    console = console or Console()
    header, rows = table_rows(profile)
    src = profile.source
    table = Table(title=f"profile {profile.name}: {src.kind}, {src.description}")
    for h in header:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(*r)
    notes = [f"model: {src.model}"] if src.model else []
    if src.hardware:
        notes.append(f"hardware: {src.hardware}")
    if src.codec:
        notes.append(f"codec: {src.codec}")
    metric = profile.accuracy_metric
    # The description may open with the metric's name ("NDS on the bevsplit world ..."): once.
    described = metric.description.startswith(metric.name)
    notes.append(
        f"accuracy: {metric.description if described else f'{metric.name} {metric.description}'}"
    )
    table.caption = "; ".join(notes)
    console.print(table)


def plot_profile(profile: Profile, path: Path) -> Path:
    """Local time (solid, left axis) and payload (dashed, right axis) against split, per precision."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    ax2 = ax.twinx()
    colors = {"fp32": "tab:blue", "fp16": "tab:orange", "fp8": "tab:green"}
    for q in PRECISIONS:
        cs: list[ConfigProfile] = sorted(
            (c for c in profile.configs if c.mode == "hybrid" and c.precision == q),
            key=lambda c: c.split or 0,
        )
        if not cs:
            continue
        k = [c.split for c in cs]
        ax.plot(k, [c.local_ms for c in cs], "-o", color=colors[q], ms=3, label=f"{q} local time")
        ax2.plot(
            k,
            [c.payload_bits / 8e6 for c in cs],
            "--s",
            color=colors[q],
            ms=3,
            label=f"{q} payload",
        )
    ax.set_xlabel("split (residual blocks run on the vehicle)")
    ax.set_ylabel("local time (ms)")
    ax2.set_ylabel("payload per frame (MB, dashed)")
    ax.grid(alpha=0.3)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", ncol=2)
    ax.set_title(
        f"{profile.name}: {profile.source.model or profile.source.description}", fontsize=9
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
