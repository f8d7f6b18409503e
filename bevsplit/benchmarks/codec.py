"""Benchmark of the feature codec on real backbone activations of a frame source (the rendered
world by default, ``--source noise`` or ``nuscenes``) and the weights given (random by default).

For each model and split: the features of ``run_local`` at fp32 (computed once per split), then
for each frame precision (fp32, fp16, fp8: the codec quantizes) x codec (zlib at level 6, which is
zlib's default and what "zlib" means when no level is given, as in the paper, which states none;
zlib level 1, also with the byte-shuffle filter; zstandard level 1, the default ``CodecConfig()``,
also with the filter; zstandard level 3; lz4 fast) x clip (10th/90th percentile on, off): raw
size at that precision, frame size, ratio, reduction, encode and decode time. The column
``default`` marks the default codec with clipping on. This is the table the paper's
"about 97 % / 90 % / 80 % reduction for FP32 / FP16 / FP8" (the paper's numbers, Section 6) is
compared against here; the values are as measured. Random weights do not have the statistics of
trained features, so the sizes are this system's, not a prediction of the paper's.
"""

from __future__ import annotations

import gc
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from bevsplit.benchmarks.report import emit, machine, write_json
from common.codec.clipping import ClipConfig
from common.codec.compression import CompressionConfig
from common.codec.frame import CodecConfig, FrameDecoder, FrameEncoder
from common.perception.model import build_model
from common.world.source import open_source

# (codec, level, filter); ("zstd", 1, "none") is the default CodecConfig()'s compression.
CODEC_SETTINGS: tuple[tuple[str, int | None, str], ...] = (
    ("zlib", 6, "none"),
    ("zlib", 1, "none"),
    ("zlib", 1, "shuffle"),
    ("zstd", 1, "none"),
    ("zstd", 1, "shuffle"),
    ("zstd", 3, "none"),
    ("lz4", None, "none"),
)
DEFAULT_SETTING = ("zstd", 1, "none")
PRECISIONS = ("fp32", "fp16", "fp8")


def default_splits(model) -> list[int]:
    """Splits 1-5 plus the first block of every stage that starts after block 5."""
    ends = model.config.stage_ends
    splits = [k for k in range(1, 6) if k <= model.num_blocks]
    starts = [1] + [e + 1 for e in ends[:-1]]
    splits += [s for s in starts if s > 5]
    return splits


def _timed(fn, repeats: int) -> tuple[Any, float]:
    """The last result and the median time of ``repeats`` calls."""
    times = []
    out = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def bench_features(
    model_name: str,
    split: int,
    feats,
    meta: dict,
    local_s: float,
    *,
    repeats: int,
    threads: int,
    codecs=CODEC_SETTINGS,
    precisions=PRECISIONS,
) -> list[dict]:
    rows = []
    shapes = " ".join(f"{n}{tuple(t.shape[1:])}" for n, t in feats.tensors.items())
    decoder = FrameDecoder(threads=threads)
    for precision in precisions:
        for codec, level, filt in codecs:
            for clip_on in (True, False):
                comp = CompressionConfig(codec=codec, level=level, threads=threads, filter=filt)
                cfg = CodecConfig(clip=ClipConfig() if clip_on else None, compression=comp)
                with FrameEncoder(cfg) as enc:

                    def encode(enc=enc, precision=precision):
                        return enc.encode(
                            feats,
                            vehicle_id=1,
                            seq=0,
                            capture_time=0.0,
                            send_time=0.0,
                            meta=meta,
                            precision=precision,
                        )

                    frame, enc_s = _timed(encode, repeats)
                _, dec_s = _timed(lambda frame=frame: decoder.decode(frame.data), repeats)
                t = frame.timings
                rows.append(
                    {
                        "model": model_name,
                        "split": split,
                        "tensors": shapes,
                        "precision": precision,
                        "codec": comp.label,
                        "filter": filt,
                        "clip": "10/90" if clip_on else "off",
                        "default": clip_on and (codec, level, filt) == DEFAULT_SETTING,
                        "fp32_MB": frame.float32_bytes / 1e6,
                        "raw_MB": frame.raw_bytes / 1e6,
                        "frame_MB": len(frame.data) / 1e6,
                        "ratio": frame.raw_bytes / len(frame.data),
                        "reduction_%": 100 * (1 - len(frame.data) / frame.raw_bytes),
                        "vs_fp32_%": 100 * (1 - len(frame.data) / frame.float32_bytes),
                        "encode_ms": enc_s * 1e3,
                        "clip_ms": t.clip_s * 1e3,
                        "quantize_ms": t.quantize_s * 1e3,
                        "compress_ms": t.compress_s * 1e3,
                        "decode_ms": dec_s * 1e3,
                        "local_fp32_ms": local_s * 1e3,
                    }
                )
                del frame  # freed by its reference count; a gc pass per cell costs 0.1 s
    decoder.close()
    return rows


def _write_json(json_out: Path, rows: list[dict], notes: dict, repeats: int, threads: int) -> None:
    payload = {
        "benchmark": "bench codec",
        "machine": machine(),
        "models": notes,
        "repeats": repeats,
        "compression_threads": threads,
        "torch_threads": torch.get_num_threads(),
        "features": "run_local(split, 'fp32') once per split on one frame of the source named "
        "per model (models.*.frames) with the weights named there; the codec quantizes to "
        "each precision",
        "paper": "the paper reports ~97/90/80 % reduction for FP32/FP16/FP8 with clipping "
        "and zlib (paper's numbers, trained BEVFormer-base on nuScenes)",
        "default_codec": "CodecConfig(): clip 10/90 (sampled percentiles above 256 Ki elements) "
        "+ zstd level 1, no filter (rows with default=true)",
        "rows": rows,
    }
    write_json(json_out, payload)


def frame_inputs(model, source: str, dataroot: Path | None):
    """One frame of ``source`` for ``model``: noise, or the first sample of a world (the cached
    default world of one short scene at the model's size when no dataroot is given) or nuScenes."""
    src = open_source(source, model.config, dataroot, max_frames=1, scenes=1, samples=2)
    if src is None:
        return model.example_inputs(seed=0), "noise (example_inputs(seed=0))"
    frame = next(iter(src))
    return frame.inputs, f"{source}: {src.dataroot} sample {frame.sample_token}"


def run(
    json_out: Path | None = None,
    models: tuple[str, ...] = ("nano", "base"),
    splits: tuple[int, ...] | None = None,
    repeats: int = 1,
    threads: int = 1,
    source: str = "world",
    dataroot: Path | None = None,
    checkpoint: str | None = None,
) -> list[dict]:
    """Measure every cell; the JSON file is rewritten after each split (a partial run keeps)."""
    rows: list[dict] = []
    notes: dict[str, Any] = {}
    for name in models:
        model = build_model(name, checkpoint=checkpoint) if checkpoint else build_model(name)
        inputs, where = frame_inputs(model, source, dataroot)
        meta = inputs.meta.to_wire()
        chosen = list(splits) if splits else default_splits(model)
        notes[name] = {"splits": chosen, "blocks": model.num_blocks, "frames": where,
                       "weights": checkpoint or "random (seeded initialisation)"}  # fmt: skip
        for split in chosen:
            if not 1 <= split <= model.num_blocks:
                continue
            t0 = time.perf_counter()
            feats = model.run_local(inputs, split=split, precision="fp32")
            local_s = time.perf_counter() - t0
            rows += bench_features(
                name, split, feats, meta, local_s, repeats=repeats, threads=threads
            )
            print(f"[bench codec] {name} split {split} done", file=sys.stderr, flush=True)
            if json_out is not None:
                _write_json(json_out, rows, notes, repeats, threads)
            del feats
            gc.collect()
        del model
        gc.collect()
    compact = [
        {
            "model": r["model"],
            "split": r["split"],
            "prec": r["precision"],
            "codec": r["codec"],
            "clip": r["clip"],
            "dflt": "*" if r["default"] else "",
            "raw_MB": r["raw_MB"],
            "frame_MB": r["frame_MB"],
            "ratio": r["ratio"],
            "red_%": r["reduction_%"],
            "vs_fp32_%": r["vs_fp32_%"],
            "enc_ms": r["encode_ms"],
            "dec_ms": r["decode_ms"],
        }
        for r in rows
    ]
    weights = "random weights" if not checkpoint else f"checkpoint {Path(checkpoint).name}"
    emit(
        f"bench codec: clip + quantize + compress of split features ({source} frames, {weights}; "
        "the paper reports about 97/90/80 % reduction for FP32/FP16/FP8, trained BEVFormer-base "
        "on nuScenes)",
        compact,
        None,
    )
    if json_out is not None:
        _write_json(json_out, rows, notes, repeats, threads)
    return rows
