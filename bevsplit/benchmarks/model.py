"""``bevsplit bench model``: BEVFormer forward times, split-point profiles and Figure-4-style plot.

- Unsplit forward time per configuration with 1 and 2 torch threads, each measured in a fresh
  subprocess (so that its peak resident memory, ``ru_maxrss``, is that forward's alone). Small
  configurations take the median of ``repeats`` runs after one warm-up; a configuration whose
  first run takes longer than ``slow_s`` is measured by that single run.
- For ``nano`` and ``base`` (``--split-configs``): the local (vehicle) time ``ms_<precision>`` of
  every split k and precision, and the feature size (``elements``; bytes ``B_<precision>``, fp8
  including its 4-byte scale per tensor). The local time of split k is the stem's and blocks
  1..k's times, each unit timed in one pass through the backbone at the precision's compute dtype
  (median of ``repeats`` passes), plus the time to cast/quantise the tensors split k sends. Feature
  sizes follow from the configuration (no compression here; the codec benchmark
  covers clipping and zlib).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from statistics import median
from typing import Any

import matplotlib
import torch

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt

from bevsplit.benchmarks.report import emit
from common.perception.model import build_model
from common.perception.model.configs import get_config
from common.perception.model.features import policy, quantize

BYTES = {"fp32": 4, "fp16": 2, "fp8": 1}


def _forward_subprocess(name: str, threads: int, repeats: int, slow_s: float) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "bevsplit.benchmarks.model_forward",
        json.dumps({"name": name, "threads": threads, "repeats": repeats, "slow_s": slow_s}),
    ]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def split_profile(name: str, threads: int, repeats: int) -> list[dict[str, Any]]:
    torch.set_num_threads(threads)
    model = build_model(name)
    x = model.example_inputs(seed=0)
    cfg = model.config
    unit_ms: dict[str, list[float]] = {}
    quant_ms: dict[str, list[float]] = {}
    for prec in BYTES:
        p = policy(prec)
        units = model._units(p.compute)
        per_pass: list[list[float]] = []
        per_quant: list[list[float]] = []
        with torch.inference_mode():
            for _ in range(repeats):
                h = x.images.to(p.compute)
                stage_outs: dict[int, torch.Tensor] = {}
                times, qt = [], []
                for i, unit in enumerate(units):
                    t0 = time.perf_counter()
                    h = unit(h)
                    times.append((time.perf_counter() - t0) * 1e3)
                    for s in cfg.out_indices:
                        if cfg.stage_ends[s] == i:
                            stage_outs[s] = h
                    if i >= 1:
                        t0 = time.perf_counter()
                        quantize(h, p)
                        for s, t in stage_outs.items():
                            if cfg.stage_ends[s] < i:
                                quantize(t, p)
                        qt.append((time.perf_counter() - t0) * 1e3)
                per_pass.append(times)
                per_quant.append(qt)
        unit_ms[prec] = [median(c) for c in zip(*per_pass, strict=True)]
        quant_ms[prec] = [median(c) for c in zip(*per_quant, strict=True)]
    rows = []
    for k in range(1, model.num_blocks + 1):
        layout = model.split_layout(k)
        elements = cfg.num_cams * sum(c * h * w for c, h, w in layout.values())
        row: dict[str, Any] = {"k": k, "tensors": "+".join(layout), "elements": elements}
        for prec in BYTES:
            row[f"ms_{prec}"] = sum(unit_ms[prec][: k + 1]) + quant_ms[prec][k - 1]
        for prec, nbytes in BYTES.items():
            row[f"B_{prec}"] = elements * nbytes + (4 * len(layout) if prec == "fp8" else 0)
        rows.append(row)
    return rows


def plot(profiles: dict[str, list[dict[str, Any]]], path: Path) -> None:
    names = list(profiles)
    fig, axes = plt.subplots(2, len(names), figsize=(5.5 * len(names), 6.5), squeeze=False)
    for col, name in enumerate(names):
        rows = profiles[name]
        ks = [r["k"] for r in rows]
        for prec, style in zip(BYTES, ("o-", "s--", "^:"), strict=True):
            axes[0][col].plot(ks, [r[f"ms_{prec}"] for r in rows], style, ms=3, label=prec)
            axes[1][col].plot(ks, [r[f"B_{prec}"] / 1e6 for r in rows], style, ms=3, label=prec)
        axes[0][col].set_title(f"BEVFormer-{name}: local time")
        axes[0][col].set_ylabel("local time [ms]")
        axes[1][col].set_title(f"BEVFormer-{name}: features sent (raw)")
        axes[1][col].set_ylabel("feature size [MB]")
        axes[1][col].set_yscale("log")
        for ax in (axes[0][col], axes[1][col]):
            ax.set_xlabel("split k (stem + blocks 1..k)")
            ax.grid(alpha=0.3)
            ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(
    json_out: Path | None,
    plot_out: Path | None,
    configs: list[str],
    split_configs: list[str],
    threads: list[int],
    repeats: int,
    slow_s: float,
    split_threads: int | None = None,
) -> None:
    for name in [*configs, *split_configs]:
        get_config(name)  # unknown names fail before any long measurement
    fwd = [_forward_subprocess(name, t, repeats, slow_s) for name in configs for t in threads]
    if split_threads is None:
        split_threads = max(threads) if threads else torch.get_num_threads()
    profiles = {
        name: split_profile(name, split_threads, repeats if name != "base" else 1)
        for name in split_configs
    }
    all_rows: list[dict[str, Any]] = []
    for name, rows in profiles.items():
        title = f"BEVFormer-{name}: local time and feature size per split ({split_threads} threads)"
        emit(title, rows, None)
        all_rows += [{"config": name, **r} for r in rows]
    if plot_out is not None and profiles:
        plot(profiles, plot_out)
        print(f"plot written to {plot_out}")
    emit(
        "BEVFormer unsplit forward (example input, random weights)",
        fwd,
        json_out,
        extra={"split_profiles": all_rows, "split_threads": split_threads},
    )
