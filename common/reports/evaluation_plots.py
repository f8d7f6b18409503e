"""Figures of the trace-based evaluation, like the paper's Figures 9-11 (``fig:dyn-par-sel-results-*``).

- ``selection.png``: share of each configuration chosen by the dynamic policy against the budget;
- ``accuracy_violations.png``: accuracy (the paper's mean, solid; the accuracy in time, dashed) and
  violations against the budget for ``dynamic``, (split=1, fp32) and (split=5, fp8), or the
  profile's most and least accurate configurations;
- ``gain.png``: accuracy gain (%) of ``dynamic`` over ``static-min-violations`` over (lat_max, budget).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only; bevsplit evaluate --plots imports this module
import matplotlib.pyplot as plt

from common.adaptation.evaluation import (
    DYNAMIC,
    MIN_VIOLATIONS,
    EvaluationResult,
    nearest,
    reference_configs,
    static_name,
)


def plot_all(result: EvaluationResult, out_dir: Path, lat_max_ms: float = 100.0) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    lm = nearest(result.lat_max_ms, lat_max_ms)
    return [
        plot_selection(result, out_dir / "selection.png", lm),
        plot_accuracy_violations(result, out_dir / "accuracy_violations.png", lm),
        plot_gain(result, out_dir / "gain.png"),
    ]


def plot_selection(result: EvaluationResult, path: Path, lat_max_ms: float) -> Path:
    budgets = result.budgets
    keys = [str(c.key) for c in result.p_array]
    shares = np.array(
        [[result.row(lat_max_ms, b, DYNAMIC).selection.get(k, 0.0) for k in keys] for b in budgets]
    )
    used = shares.sum(axis=0) > 0
    fig, ax = plt.subplots(figsize=(8, 4.5))
    bottom = np.zeros(len(budgets))
    x = np.arange(len(budgets))
    cmap = plt.get_cmap("tab20")
    for j, key in enumerate(keys):
        if not used[j]:
            continue
        ax.bar(x, shares[:, j], bottom=bottom, label=key, color=cmap(j % 20), width=0.8)
        bottom += shares[:, j]
    ax.set_xticks(x, [f"{b * 100:.0f}" for b in budgets], rotation=45)
    ax.set_xlabel("bandwidth budget (% of the trace)")
    ax.set_ylabel("share of decisions")
    ax.set_ylim(0, 1)
    ax.set_title(f"Dynamic selection, lat_max = {lat_max_ms:g} ms ({result.estimator} estimator)")
    ax.legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.01, 1))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_accuracy_violations(result: EvaluationResult, path: Path, lat_max_ms: float) -> Path:
    hi, lo = reference_configs(result)
    policies = [(DYNAMIC, "dynamic"), (static_name(hi), hi), (static_name(lo), lo)]
    budgets = np.array(result.budgets) * 100
    metric = result.profile.accuracy_metric.label
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for policy, label in policies:
        rows = [result.row(lat_max_ms, b, policy) for b in result.budgets]
        (line,) = ax1.plot(budgets, [r.mean_accuracy for r in rows], marker="o", ms=3, label=label)
        ax1.plot(
            budgets, [r.accuracy_in_time for r in rows], ls="--", marker=".", ms=3,
            color=line.get_color(), label=f"{label}, in time",
        )  # fmt: skip
        ax2.plot(budgets, [r.violations for r in rows], marker="o", ms=3, label=label)
    ax1.set_xlabel("bandwidth budget (%)")
    ax1.set_ylabel(f"accuracy ({metric})")
    late = "0" if result.in_time_rule.fallback is None else result.in_time_rule.fallback
    ax1.set_title(f"solid: mean; dashed: in time (late or lost scores {late})", fontsize=9)
    ax2.set_xlabel("bandwidth budget (%)")
    ax2.set_ylabel(f"latency-bound violations (of {result.steps} steps)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"lat_max = {lat_max_ms:g} ms, {result.estimator} estimator")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def gain_matrix(result: EvaluationResult) -> np.ndarray:
    """Accuracy gain (%) of dynamic over static-min-violations, shape (lat_max, budget)."""
    g = np.zeros((len(result.lat_max_ms), len(result.budgets)))
    for i, lm in enumerate(result.lat_max_ms):
        for j, b in enumerate(result.budgets):
            dyn = result.row(lm, b, DYNAMIC).mean_accuracy
            base = result.row(lm, b, MIN_VIOLATIONS).mean_accuracy
            g[i, j] = (dyn / base - 1.0) * 100.0 if base else np.nan
    return g


def plot_gain(result: EvaluationResult, path: Path) -> Path:
    g = gain_matrix(result)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    im = ax1.imshow(
        g,
        origin="lower",
        aspect="auto",
        cmap="viridis",
        extent=(
            result.budgets[0] * 100,
            result.budgets[-1] * 100,
            result.lat_max_ms[0],
            result.lat_max_ms[-1],
        ),
    )
    fig.colorbar(im, ax=ax1, label="accuracy gain (%)")
    ax1.set_xlabel("bandwidth budget (%)")
    ax1.set_ylabel("lat_max (ms)")
    ax1.set_title("dynamic vs fewest-violations static")
    for lm in sorted({nearest(result.lat_max_ms, t) for t in (50, 100, 150, 250)}):
        i = result.lat_max_ms.index(lm)
        ax2.plot(np.array(result.budgets) * 100, g[i], label=f"lat_max {lm:g} ms")
    ax2.set_xlabel("bandwidth budget (%)")
    ax2.set_ylabel("accuracy gain (%)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
