"""The fleet study's figures (``bevsplit fleet``): violation rate and mean accuracy against
vehicles per cell, one line per cell and cloud worker count (:func:`fleet_figure`); and, with
both adaptations swept, accuracy within the deadline against vehicles per cell, one line per cell
capacity and adaptation, each point labelled with the cloud workers it needs
(:func:`coordination_figure`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; bevsplit fleet imports this module when it draws
import matplotlib.pyplot as plt


def fleet_figure(
    points: Sequence[Mapping[str, Any]], path: Path, title: str = "", accuracy: str = "NDS"
) -> Path:
    """``points``: dicts with ``vehicles``, ``workers``, ``violation_rate``, ``mean_accuracy``
    and ``accuracy_within_deadline`` (as in ``fleet.json``); ``accuracy``: what the profile's
    accuracy is (:attr:`~common.adaptation.profile.AccuracyMetric.label`). Writes a PNG of two
    panels."""
    fig, (ax_v, ax_a) = plt.subplots(1, 2, figsize=(10, 4))
    cells = list(dict.fromkeys(p.get("cell", "") for p in points))
    for cell, w in sorted({(p.get("cell", ""), p["workers"]) for p in points},
                          key=lambda k: (cells.index(k[0]), k[1])):  # fmt: skip
        mine = sorted(
            (p for p in points if p["workers"] == w and p.get("cell", "") == cell),
            key=lambda p: p["vehicles"],
        )
        xs = [p["vehicles"] for p in mine]
        label = (f"{cell}, " if len(cells) > 1 else "") + f"{w} worker" + ("s" if w != 1 else "")
        ax_v.plot(xs, [p["violation_rate"] for p in mine], marker="o", label=label)
        line = ax_a.plot(xs, [p["mean_accuracy"] for p in mine], marker="o", label=label)[0]
        ax_a.plot(
            xs, [p["accuracy_within_deadline"] for p in mine], marker="x", linestyle="--",
            color=line.get_color(), label=f"{label}, within deadline",
        )  # fmt: skip
    ticks = sorted({p["vehicles"] for p in points})
    for ax in (ax_v, ax_a):
        ax.set_xscale("log")
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("vehicles per cell")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    ax_v.set_ylabel("violation rate (violated or lost)")
    ax_v.set_ylim(-0.02, 1.02)
    ax_a.set_ylabel(f"mean accuracy ({accuracy})")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def study_title(doc: Mapping[str, Any]) -> str:
    """The figures' title, from ``fleet.json`` itself (so a saved study can be redrawn)."""
    return (
        f"{doc['profile']} profile, {doc['cell']} cell ({doc.get('cell_model', 'packet')} level), "
        f"{1e3 / doc['period_ms']:g} Hz, lat_max {doc['lat_max_ms']:g} ms, {doc['estimator']}, "
        f"{doc['duration_s']:g} s simulated"
    )


def spread_labels(wanted: Sequence[float], gap: float, low: float, high: float) -> list[float]:
    """Centres for labels ``gap`` apart, each as near its ``wanted`` centre as the others allow,
    all within ``[low, high]`` (one axis, any unit; returned in the order given). Labels that
    would overlap form a block centred on their wanted centres' mean; blocks merge until none
    overlap."""
    order = sorted(range(len(wanted)), key=lambda i: wanted[i])
    blocks: list[list[int]] = []  # each block: indices into ``order``, placed back to back

    def start(block: list[int]) -> float:
        first = sum(wanted[order[k]] - (k - block[0]) * gap for k in block) / len(block)
        return min(max(first, low), high - (len(block) - 1) * gap)

    for k in range(len(order)):
        blocks.append([k])
        while len(blocks) > 1 and start(blocks[-2]) + len(blocks[-2]) * gap > start(blocks[-1]):
            last = blocks.pop()
            blocks[-1].extend(last)
    placed = [0.0] * len(wanted)
    for block in blocks:
        first = start(block)
        for k in block:
            placed[order[k]] = first + (k - block[0]) * gap
    return placed


#: Worker labels: font size (points), the distance between two labels' centres and from a point
#: to its label (points; each label on a white ground, so a line crossing it leaves it legible), and the room kept at each end of the logarithmic vehicle axis (a factor).
LABEL_FONT = 6.5
LABEL_GAP = 8.5
LABEL_OFFSET = 4.0
X_MARGIN = 1.35


def coordination_figure(rows: Sequence[Mapping[str, Any]], path: Path, title: str = "") -> Path:
    """``rows``: ``fleet.json``'s ``best_over_workers`` (``adaptation``, ``capacity_mbps``,
    ``budget``, ``vehicles``, ``accuracy_within_deadline``, ``workers_needed``). One colour per
    capacity; independent dashed, coordinated solid; each point labelled ``w<workers needed>``
    in its line's colour, left of the point for independent, right for coordinated."""
    fig = coordination_axes(rows, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def coordination_axes(rows: Sequence[Mapping[str, Any]], title: str = "") -> Any:
    """The figure :func:`coordination_figure` saves (a matplotlib ``Figure``, laid out: no text
    overlaps another, the worker labels lie inside the axes and the legend beside them)."""
    fig, ax = plt.subplots(figsize=(11, 4.8), dpi=120)
    lines = sorted(
        {(r.get("cell", ""), r["budget"]) for r in rows},
        key=lambda k: min(
            r["capacity_mbps"] for r in rows if (r.get("cell", ""), r["budget"]) == k
        ),
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    marks: list[tuple[float, float, str, str, int]] = []  # x, y, text, colour, side
    for i, (cell, b) in enumerate(lines):
        colour = colours[i % len(colours)]
        for a, style, mark, side in (("independent", "--", "x", -1), ("coordinated", "-", "o", 1)):
            mine = sorted(
                (r for r in rows
                 if r.get("cell", "") == cell and r["budget"] == b and r["adaptation"] == a),
                key=lambda r: r["vehicles"],
            )  # fmt: skip
            if not mine:
                continue
            xs = [r["vehicles"] for r in mine]
            ys = [r["accuracy_within_deadline"] for r in mine]
            cap = mine[0]["capacity_mbps"]
            name = f"{cell}{f' x{b:g}' if b != 1 else ''}, " if cell else ""
            ax.plot(xs, ys, linestyle=style, marker=mark, color=colour,
                    label=f"{name}{cap:.1f} Mbit/s, {a}")  # fmt: skip
            marks += [(x, y, f"w{r['workers_needed']}", colour, side)
                      for x, y, r in zip(xs, ys, mine, strict=True)]  # fmt: skip
    ticks = sorted({r["vehicles"] for r in rows})
    ax.set_xscale("log")
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlim(ticks[0] / X_MARGIN, ticks[-1] * X_MARGIN)
    ax.set_ylim(0, 1.1 * max((m[1] for m in marks), default=0.0) or 1.0)
    ax.set_xlabel("vehicles per cell")
    ax.set_ylabel("accuracy within the deadline (late or lost: 0)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title(
        "independent (dashed, wN left of the point) vs coordinated (solid, wN right of it); "
        "wN: cloud workers needed",
        fontsize=8,
    )
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _label_points(ax, marks)
    return fig


def _label_points(ax: Any, marks: Sequence[tuple[float, float, str, str, int]]) -> None:
    """Each mark's text beside its point, on its side (-1 left, 1 right); the labels of one side
    of one x are spread apart (:func:`spread_labels`) within the axes, a thin line in the label's
    colour joining a label moved off its point. Call once the axes' place and limits are final."""
    to_pt = 72.0 / ax.figure.dpi
    box = ax.get_window_extent()
    low = box.y0 * to_pt + LABEL_GAP / 2 + 1
    high = box.y1 * to_pt - LABEL_GAP / 2 - 1
    for x, side in sorted({(m[0], m[4]) for m in marks}):
        mine = [m for m in marks if m[0] == x and m[4] == side]
        at = [ax.transData.transform((x, m[1]))[1] * to_pt for m in mine]
        for (_, y, text, colour, _), y_pt, centre in zip(
            mine, at, spread_labels(at, LABEL_GAP, low, high), strict=True
        ):
            moved = abs(centre - y_pt) > 2
            ax.annotate(
                text, (x, y), xytext=(side * LABEL_OFFSET * (2 if moved else 1), centre - y_pt),
                textcoords="offset points", ha="left" if side > 0 else "right", va="center",
                fontsize=LABEL_FONT, color=colour,
                bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8},
                arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.5, "alpha": 0.7,
                            "shrinkA": 0, "shrinkB": 2} if moved else None,
            )  # fmt: skip
