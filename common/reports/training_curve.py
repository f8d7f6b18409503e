"""The learning curve of a training run (``bevsplit checkpoints curve``): the loss per step from
``NAME.curve.csv`` (:mod:`common.perception.training.loop`), smoothed, with the learning rate, and
the held-out NDS of the checkpoints that were scored (``bevsplit score --json``, which records the
checkpoint's step)."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only; this module is imported by the command that draws
import matplotlib.pyplot as plt

from common.datasets.metric_names import WORLD_NDS

#: Steps in the loss's moving average.
SMOOTH_STEPS = 200


def read_curve(path: Path) -> dict[str, np.ndarray]:
    """The curve's columns (``step``, ``loss``, ``lr``, ...) as arrays; rows of a step seen again
    (a resume from an earlier checkpoint) replace the earlier ones."""
    rows: dict[int, dict[str, str]] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"step", "loss"} <= set(reader.fieldnames):
            raise ValueError(f"{path}: not a training curve (no step and loss columns)")
        for row in reader:
            rows[int(row["step"])] = row
    steps = sorted(rows)
    names = list(next(iter(rows.values())).keys()) if rows else ["step", "loss"]
    return {n: np.array([float(rows[s][n]) for s in steps]) for n in names}


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """The trailing mean over ``n`` values (fewer at the start)."""
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - n, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def curve_figure(
    curve: dict[str, np.ndarray], scores: Sequence[dict[str, Any]], path: Path, title: str
) -> Path:
    """Loss (raw and smoothed) and learning rate against the step; the held-out NDS of ``scores``
    (each with ``step``, ``nds``, ``mean_ap`` and ``nds_standard_error``, as ``bevsplit score
    --json`` writes them) on a
    second axis. Writes a PNG."""
    fig, (ax_l, ax_s) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    steps, loss = curve["step"], curve["loss"]
    ax_l.plot(steps, loss, color="0.8", linewidth=0.5, label="loss per step")
    ax_l.plot(steps, moving_average(loss, SMOOTH_STEPS), color="C0",
              label=f"mean of {SMOOTH_STEPS} steps")  # fmt: skip
    ax_l.set_xlabel("step")
    ax_l.set_ylabel("training loss (focal + L1, all decoder layers)")
    ax_l.set_ylim(0, float(np.percentile(loss, 99.5)) if len(loss) else 1)
    if "lr" in curve:
        ax_r = ax_l.twinx()
        ax_r.plot(steps, curve["lr"], color="C3", linewidth=1, label="learning rate")
        ax_r.set_ylabel("learning rate", color="C3")
    ax_l.legend(loc="upper right")
    pts = sorted(scores, key=lambda s: s["step"])
    xs = [p["step"] for p in pts]
    nds = [p["nds"] for p in pts]
    se = [p.get("nds_standard_error") or 0.0 for p in pts]
    metric = next((p["metric"] for p in pts if p.get("metric")), WORLD_NDS)  # as score names it
    ax_s.errorbar(xs, nds, yerr=se, marker="o", capsize=3, label=f"{metric} (+- bootstrap s.e.)")
    ax_s.plot(xs, [p["mean_ap"] for p in pts], marker="s", label="mAP")
    ax_s.set_xlim(0, max([*xs, float(steps[-1]) if len(steps) else 1.0]) * 1.05)
    ax_s.set_ylim(0, max([0.4, *nds]) * 1.1)
    ax_s.set_xlabel("step")
    ax_s.set_ylabel("on the held-out bevsplit world")
    ax_s.legend(loc="lower right")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
