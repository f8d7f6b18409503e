"""``bevsplit bench engines``: the compute engines side by side, per model, split and part.

For each model, engine (``torch``: eager, the reference; ``torch-compiled``; ``onnx``) and split
k, in one process: the vehicle part (``run_local`` at fp32: stem + blocks 1..k), the cloud part
(``run_cloud`` without a previous BEV: blocks k+1..n, neck, encoder, decoder, decoding) and the
cloud part's convolutional half alone (``backbone``: blocks k+1..n and the neck) on one
frame of the model's example input, ``repeats`` timed runs after one warm-up: the median, p10 and
p90 (ms), the first call's cost (``first_s``: the export or the compile with its first run,
``cached`` when the ONNX file came from the cache), the speed-up against torch eager and the
largest difference from torch's outputs (features; class scores). torch runs ``threads`` intra-op
threads (``torch.set_num_threads``) and ONNX Runtime as many (``intra_op_num_threads``, one
inter-op thread). The summary checks the issue's targets on the fastest non-reference engine:
vehicle part within 1.2x of ONNX Runtime's time and at least 3x faster than torch eager, cloud part
at least 2x faster, with the bound on the cloud's ratio (``bound_vs_torch``: torch's cloud over the
fastest backbone; no float32 engine with convolutions no faster than those gets above it); the
load average is recorded with the figures (a shared machine).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from bevsplit.benchmarks.report import BenchError, emit

ENGINE_NAMES = ("torch", "torch-compiled", "onnx")


def _times(fn, repeats: int, sync=lambda: None) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "median_ms": float(np.median(a)),
        "p10_ms": float(np.percentile(a, 10)),
        "p90_ms": float(np.percentile(a, 90)),
    }


def _compute(model: Any, engine: str, *, threads: int, cache_dir, compile: bool, provider: str):
    if engine == "torch":
        return model
    from common.compute.runtimes import parts_model  # lazy: loads onnxruntime

    return parts_model(
        model, engine, threads=threads, cache_dir=cache_dir, compile=compile, provider=provider
    )


def _diff(a, b) -> float:
    return float((a - b).abs().max())


def measure_model(
    name: str,
    splits: tuple[int, ...],
    engines: tuple[str, ...],
    *,
    repeats: int,
    threads: int,
    cache_dir: Path | None,
    compile: bool,
    provider: str = "cpu",
    device: str = "cpu",
) -> list[dict[str, Any]]:
    import torch  # lazy: the CLI's --help must not load torch

    from common.perception.device import resolve_device
    from common.perception.model import build_model

    torch.set_num_threads(threads)
    dev = resolve_device(device)
    model = build_model(name).to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for k in splits:
        if not 1 <= k <= model.num_blocks:
            raise BenchError(f"--splits: {k} is out of range 1..{model.num_blocks} for {name}")
    inputs = model.example_inputs(seed=0)
    rows = []
    ref: dict[tuple[int, str], Any] = {}
    for engine in engines:
        compute = _compute(
            model, engine, threads=threads, cache_dir=cache_dir, compile=compile, provider=provider
        )
        runtime = getattr(compute, "runtime", None)
        for k in splits:
            for part in ("vehicle", "cloud", "backbone"):
                cached = None
                first_s = 0.0
                if runtime is not None:
                    cached = _in_cache(runtime, k, part)
                    first_s = runtime.prepare(k, part)
                feats = compute.run_local(inputs, k, "fp32")
                with torch.inference_mode():
                    if part == "vehicle":
                        ms = _times(
                            lambda c=compute, k=k: c.run_local(inputs, k, "fp32"), repeats, sync
                        )
                        out = feats.tensors["x"].cpu()
                    elif part == "cloud":
                        ms = _times(
                            lambda c=compute, f=feats, k=k: c.run_cloud(f, inputs.meta, k),
                            repeats,
                            sync,
                        )
                        out = torch.from_numpy(compute.run_cloud(feats, inputs.meta, k).scores)
                    else:
                        run = _backbone(model, compute, k, feats, inputs)
                        ms = _times(run, repeats, sync)
                        out = torch.cat([t.reshape(-1).cpu() for t in run()])
                row = {"model": name, "engine": engine, "split": k, "part": part, **_stats(ms)}
                row["first_s"] = first_s
                row["cached"] = cached
                if runtime is not None:  # how it ran: the cloud graph, the fused attention
                    desc = runtime.describe()
                    row["how"] = ", ".join(
                        f"{key} {desc[key]}" for key in ("cloud_graph", "fused_attention")
                        if key in desc and part == "cloud"
                    )  # fmt: skip
                if engine == "torch":
                    ref[(k, part)] = (out, row["median_ms"])
                    row["speedup"] = 1.0
                    row["max_abs_diff"] = 0.0
                elif (k, part) in ref:
                    r, r_ms = ref[(k, part)]
                    row["speedup"] = r_ms / row["median_ms"]
                    same = r.shape == out.shape
                    row["max_abs_diff"] = _diff(r, out) if same else None
                rows.append(row)
    return rows


def _backbone(model: Any, compute: Any, k: int, feats: Any, inputs: Any):
    """The cloud part's convolutional half alone on ``compute`` (blocks k+1..n and the neck, the
    split's tensors of one frame in, the neck's levels out): what every engine that computes it
    in float32 pays, whatever its BEV head (the bound in :func:`targets`)."""
    from common.compute.parts import BackbonePart

    cams = model.config.num_cams
    flat = model.cloud_inputs(feats, inputs.meta, k, None)[0]
    tensors = tuple(t[:cams] for t in flat.values())
    if compute is model:  # torch eager
        part = BackbonePart(model, k).eval()
        return lambda: part(*tensors)
    return lambda: compute.runtime.backbone(k, tensors)


def _in_cache(runtime: Any, split: int, part: str) -> bool | None:
    if getattr(runtime, "name", "") != "onnx":
        return None
    from common.compute.export import cache_path  # lazy: torch

    path = cache_path(runtime.cache_dir, runtime.model, split, part, "fp32", runtime.whash)
    return path.is_file()


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per model, split and part: the fastest engine and the issue's ratios."""
    out = []
    keys = sorted({(r["model"], r["split"], r["part"]) for r in rows if r["part"] != "backbone"})
    for model, split, part in keys:
        group = {r["engine"]: r["median_ms"] for r in rows if (r["model"], r["split"], r["part"])
                 == (model, split, part)}  # fmt: skip
        fastest = min(group, key=group.__getitem__)
        row: dict[str, Any] = {"model": model, "split": split, "part": part, "fastest": fastest}
        if "torch" in group:
            row["vs_torch"] = group["torch"] / group[fastest]
            row["target_vs_torch"] = 3.0 if part == "vehicle" else 2.0
            row["met_vs_torch"] = row["vs_torch"] >= row["target_vs_torch"]
        if part == "cloud" and "torch" in group:
            # An engine whose convolutions run as fast as the fastest engine's here cannot beat
            # the torch cloud over that backbone alone (a BEV head that cost nothing).
            bb = [r["median_ms"] for r in rows if r["part"] == "backbone"
                  and (r["model"], r["split"]) == (model, split)]  # fmt: skip
            if bb:
                row["bound_vs_torch"] = group["torch"] / min(bb)
        if part == "vehicle" and "onnx" in group:
            row["vs_onnx"] = group[fastest] / group["onnx"]
            row["met_within_1.2x_onnx"] = row["vs_onnx"] <= 1.2
        out.append(row)
    return out


def run(
    *,
    json_out: Path | None,
    models: tuple[str, ...],
    splits: tuple[int, ...],
    engines: tuple[str, ...],
    repeats: int,
    threads: int,
    cache_dir: Path | None,
    compile: bool,
    provider: str = "cpu",
    device: str = "cpu",
) -> None:
    from common.compute.onnx_engine import PROVIDERS
    from common.perception.device import DeviceError, resolve_device

    try:
        resolve_device(device)
    except DeviceError as e:
        raise BenchError(str(e)) from e

    if provider not in PROVIDERS:
        raise BenchError(
            f"--provider: expected one of {', '.join(PROVIDERS)}, got {provider[:40]!r}"
        )
    bad = [e for e in engines if e not in ENGINE_NAMES]
    if bad or not engines:
        raise BenchError(f"--engines: expected some of {', '.join(ENGINE_NAMES)}, got {bad}")
    if "onnx" in engines:
        from common.compute.onnx_engine import onnxruntime_available

        if not onnxruntime_available():
            raise BenchError(
                "--engines onnx: onnxruntime is not installed (pip install -e '.[onnx]')"
            )
    from common.perception.model.configs import MODEL_NAMES

    for m in models:
        if m not in MODEL_NAMES:
            raise BenchError(f"--models: unknown model {m!r}; expected some of {MODEL_NAMES}")
    load_before = os.getloadavg()
    rows: list[dict[str, Any]] = []
    for m in models:
        rows += measure_model(
            m, splits, engines, repeats=repeats, threads=threads, cache_dir=cache_dir,
            compile=compile, provider=provider, device=device,
        )  # fmt: skip
    summary = targets(rows)
    extra = {
        "threads": threads,
        "repeats": repeats,
        "compile": compile,
        "provider": provider,
        "device": device,
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "targets": summary,
    }
    emit("compute engines (ms per frame)", rows, json_out, extra)
    emit("targets: the fastest engine per part", summary, None)
    la = extra["loadavg_after"]
    print(f"load average before {load_before[0]:.2f}, after {la[0]:.2f} (1 min)")
