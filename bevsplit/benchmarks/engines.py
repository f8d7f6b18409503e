"""``bevsplit bench engines``: the compute engines side by side, per model, split and part.

For each model, engine (``torch``: eager, the reference; ``torch-compiled``; ``onnx``) and split
k, in one process: the vehicle part (``run_local`` at fp32: stem + blocks 1..k), the cloud part
(``run_cloud`` without a previous BEV: blocks k+1..n, neck, encoder, decoder, decoding) and the
cloud part's convolutional half alone (``backbone``: blocks k+1..n and the neck) on one frame of
the model's example input, ``repeats`` timed runs after one warm-up, the engines' runs
interleaved (one of each in turn, so they share the machine's drifts): the median, p10 and p90
(ms), the first call's cost (``first_s``: the export or the compile with its first run,
``cached`` when the ONNX file came from the cache), the speed-up against torch eager and the
largest difference from torch's outputs (features; class scores; the neck's levels). torch runs
``threads`` intra-op threads (``torch.set_num_threads``) and ONNX Runtime as many
(``intra_op_num_threads``, one inter-op thread). The summary checks the issue's targets on the
fastest non-reference engine: vehicle part within 1.2x of ONNX Runtime's time and at least 3x
faster than torch eager, cloud part at least 2x faster, with the bound on the cloud's ratio
(``bound_vs_torch``: torch's cloud over the fastest backbone; no float32 engine whose
convolutions are no faster than those gets above it); the load average is recorded with the
figures (a shared machine).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevsplit.benchmarks.report import BenchError, check_models, emit
from common.compute.export import cache_path
from common.compute.onnx_engine import PROVIDERS, onnxruntime_available
from common.compute.parts import BackbonePart
from common.compute.runtimes import parts_model
from common.perception.device import DeviceError, resolve_device
from common.perception.model import build_model

ENGINE_NAMES = ("torch", "torch-compiled", "onnx")


def _interleaved(fns: dict[str, Any], repeats: int, sync=lambda: None) -> dict[str, list[float]]:
    """Each function once (warm-up), then ``repeats`` rounds of each in turn: the engines share
    whatever the machine does meanwhile (a shared machine's load drifts over minutes), so their
    ratios hold better than with one engine's runs after the other's."""
    for fn in fns.values():
        fn()
    out: dict[str, list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            out[key].append((time.perf_counter() - t0) * 1e3)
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
    torch.set_num_threads(threads)
    dev = resolve_device(device)
    model = build_model(name).to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for k in splits:
        if not 1 <= k <= model.num_blocks:
            raise BenchError(f"--splits: {k} is out of range 1..{model.num_blocks} for {name}")
    inputs = model.example_inputs(seed=0)
    computes = {
        e: _compute(model, e, threads=threads, cache_dir=cache_dir, compile=compile,
                    provider=provider)
        for e in engines
    }  # fmt: skip
    rows = []
    for k in splits:
        for part in ("vehicle", "cloud", "backbone"):
            rows += _measure_part(model, computes, k, part, inputs, repeats, sync)
    return rows


def _measure_part(model, computes: dict[str, Any], k: int, part: str, inputs, repeats: int, sync):
    """One part at split ``k`` on every engine, their timed runs interleaved."""
    fns, outs, info = {}, {}, {}
    for engine, compute in computes.items():
        runtime = getattr(compute, "runtime", None)
        cached, first_s = None, 0.0
        if runtime is not None:
            cached = _in_cache(runtime, k, part)
            first_s = runtime.prepare(k, part)
        feats = compute.run_local(inputs, k, "fp32")
        with torch.inference_mode():
            if part == "vehicle":
                fn = lambda c=compute: c.run_local(inputs, k, "fp32")  # noqa: E731
                outs[engine] = feats.tensors["x"].cpu()
            elif part == "cloud":
                fn = lambda c=compute, f=feats: c.run_cloud(f, inputs.meta, k)  # noqa: E731
                outs[engine] = torch.from_numpy(fn().scores)
            else:
                fn = _backbone(model, compute, k, feats, inputs)
                outs[engine] = torch.cat([t.reshape(-1).cpu() for t in fn()])
        fns[engine] = fn
        how = ""
        if runtime is not None and part == "cloud":  # how it ran: cloud graph, fused attention
            desc = runtime.describe()
            how = ", ".join(f"{key} {desc[key]}" for key in ("cloud_graph", "fused_attention")
                            if key in desc)  # fmt: skip
        info[engine] = (first_s, cached, runtime is not None, how)
    with torch.inference_mode():
        times = _interleaved(fns, repeats, sync)
    rows = []
    ref = outs.get("torch")
    ref_ms = float(np.median(times["torch"])) if "torch" in times else None
    for engine in computes:
        first_s, cached, has_runtime, how = info[engine]
        row = {"model": model.config.name, "engine": engine, "split": k, "part": part,
               **_stats(times[engine]), "first_s": first_s, "cached": cached}  # fmt: skip
        if has_runtime:
            row["how"] = how
        if engine == "torch":
            row["speedup"], row["max_abs_diff"] = 1.0, 0.0
        elif ref is not None:
            row["speedup"] = ref_ms / row["median_ms"]
            same = ref.shape == outs[engine].shape
            row["max_abs_diff"] = _diff(ref, outs[engine]) if same else None
        rows.append(row)
    return rows


def _backbone(model: Any, compute: Any, k: int, feats: Any, inputs: Any):
    """The cloud part's convolutional half alone on ``compute`` (blocks k+1..n and the neck, the
    split's tensors of one frame in, the neck's levels out): what every engine that computes it
    in float32 pays, whatever its BEV head (the bound in :func:`targets`)."""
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
    if "onnx" in engines and not onnxruntime_available():
        raise BenchError("--engines onnx: onnxruntime is not installed (pip install -e '.[onnx]')")
    check_models(models)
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
