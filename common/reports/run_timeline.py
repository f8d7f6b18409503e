"""A live run's plots over time (``timeline.png``: bandwidth, chosen configuration, selection
shares and violations per window, latency) and the report a run folder gets (``report.json`` and
the figure, the breakdown printed): :mod:`common.reports.run_report`'s tables and windows drawn.
The commands that report (``bevsplit run``, ``simulate``, ``report``) import this module when they
draw; the readers of runs (compare, the exports) import :mod:`~common.reports.run_report` alone."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt

from common.reports.breakdown_table import print_breakdown
from common.reports.run_report import (
    WINDOW_S,
    accuracy_text,
    breakdown,
    load_summary,
    load_telemetry,
    windows,
)
from common.reports.titles import fit_suptitle

#: Configurations named in the shares panel (the most used); the rest are summed as ``other``.
SHARES_SHOWN = 6


def _config_order(key: str) -> tuple[int, int, str]:
    if key.startswith("split="):
        split, prec = key[len("split=") :].split(",")
        return (0, int(split), prec)
    return (1, 0, key)


def _plot_windows(ax, rows: list[dict[str, Any]], window_s: float) -> None:
    totals: dict[str, float] = {}
    for w in rows:
        for k, v in w["selection"].items():
            totals[k] = totals.get(k, 0.0) + v * w["frames"]
    shown = sorted(totals, key=lambda k: -totals[k])[:SHARES_SHOWN]
    shown.sort(key=_config_order)
    # Each window's values hold to its end: the last one is repeated at the last window's end.
    ext = [*rows, rows[-1]]
    x = np.array([w["start_s"] for w in rows] + [rows[-1]["start_s"] + window_s])
    layers = [np.array([w["selection"].get(k, 0.0) for w in ext]) for k in shown]
    other = np.clip(1.0 - np.sum(layers, axis=0), 0.0, 1.0) if layers else np.ones(len(ext))
    labels = [*shown, "other"] if np.any(other > 1e-9) else shown
    if np.any(other > 1e-9):
        layers.append(other)
    ax.stackplot(x, *layers, labels=labels, step="post", alpha=0.8)
    ax.plot(
        x, [w["violation_rate"] for w in ext], "k.-", drawstyle="steps-post", lw=1.2,
        label="violated or lost",
    )  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"share per {window_s:g} s")
    ax.legend(fontsize=6, ncol=4, loc="upper left", framealpha=0.6)
    ax.grid(alpha=0.3)


def plot_timeline(
    records: list[dict[str, Any]], lat_max_ms: float | None, path: Path, title: str | None = None
) -> Path:
    """Bandwidth (true, estimated, measured), chosen configuration, selection shares and
    violations per window, and latency against time (:func:`timeline_figure`), saved to
    ``path``."""
    fig = timeline_figure(records, lat_max_ms, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def timeline_figure(
    records: list[dict[str, Any]], lat_max_ms: float | None, title: str | None = None
) -> Any:
    """The timeline's figure, its title wrapped to fit (:func:`common.reports.titles.fit_suptitle`)."""
    t0 = min(float(r["capture_time"]) for r in records)
    t = np.array([float(r["capture_time"]) - t0 for r in records])

    def col(key: str) -> np.ndarray:
        return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])

    fig, (a1, a2, a4, a3) = plt.subplots(
        4, 1, figsize=(9, 10.5), sharex=True, gridspec_kw={"height_ratios": [1, 1, 0.8, 1]}
    )
    if np.isfinite(col("bw_true_mbps")).any():
        a1.step(
            t, col("bw_true_mbps"), where="post", label="true (trace x budget)", color="k", lw=1
        )
    a1.plot(t, col("bw_estimate_mbps"), "o-", ms=2.5, lw=1, label="estimate (used by optPar)")
    a1.plot(t, col("bw_sample_mbps"), "x", ms=3, label="measured goodput sample")
    a1.set_ylabel("uplink Mbit/s")
    a1.legend(fontsize=7)
    a1.grid(alpha=0.3)
    keys = sorted({r["config"] for r in records}, key=_config_order)
    idx = {k: i for i, k in enumerate(keys)}
    a2.plot(t, [idx[r["config"]] for r in records], "s", ms=3)
    a2.set_yticks(range(len(keys)), keys, fontsize=7)
    a2.set_ylabel("configuration")
    a2.grid(alpha=0.3)
    _plot_windows(a4, windows(records), WINDOW_S)
    e2e = col("e2e_ms")
    lost = np.array([bool(r.get("lost")) for r in records])
    viol = np.array([bool(r.get("violation")) for r in records])
    ok = ~lost & ~viol
    a3.plot(t[ok], e2e[ok], "o", ms=2.5, label="within bound")
    a3.plot(t[viol & ~lost], e2e[viol & ~lost], "o", ms=3, color="tab:red", label="violation")
    if lost.any():
        y = lat_max_ms if lat_max_ms else np.nanmax(e2e) if np.isfinite(e2e).any() else 1.0
        a3.plot(t[lost], np.full(lost.sum(), y), "x", color="tab:red", label="lost")
    if lat_max_ms:
        a3.axhline(lat_max_ms, color="k", ls="--", lw=1, label="lat_max")
    a3.set_ylabel("end-to-end ms")
    a3.set_xlabel("time since first capture (s)")
    a3.legend(fontsize=7)
    a3.grid(alpha=0.3)
    if title:
        fit_suptitle(fig, title, fontsize=8)
    fig.tight_layout()
    return fig


def write_report(run_dir: Path, console=None) -> dict[str, Any]:
    """Print the breakdown, write ``report.json`` and ``timeline.png`` into the run folder."""
    run_dir = Path(run_dir)
    records = load_telemetry(run_dir)
    summary = load_summary(run_dir)
    lat_max = summary.get("lat_max_ms")
    rows = breakdown(records)
    print_breakdown(rows, f"run {run_dir}: {len(records)} frames, lat_max {lat_max} ms", console)
    acc = accuracy_text(summary)
    plot_timeline(records, lat_max, run_dir / "timeline.png", title=acc)
    report = {"breakdown": rows, "windows": windows(records), "summary": summary}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    return report


def _json_default(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    raise TypeError(type(v).__name__)
