"""Benchmark of fragmentation + reassembly, and of the codec's encode time against local compute.

Throughput: one process fragments encoded-frame-sized byte strings into datagrams of 1200 bytes
and of 8 KiB and feeds them, in order, into a :class:`~common.fragments.Reassembler` (no sockets:
the sans-IO cores only); datagrams/s and Gbit/s of frame bytes. Target: at least 1 Gbit/s.

Encode vs compute: the ``nano`` model's local part for split 1 (``run_local``) against the
codec's encode time for the same frame (clip 10/90, zlib at its default level 6, one thread), per
precision. Target: encode time below local compute time.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

from bevsplit.benchmarks.report import emit, machine

DATAGRAM_SIZES = (1200, 8190)  # 8190: common.transport.MAX_DATAGRAM_BYTES


def throughput(frame_bytes: int, datagram_size: int, seconds: float) -> dict:
    from common.fragments import Fragmenter, FrameComplete, Reassembler, ReassemblerConfig

    frame = os.urandom(frame_bytes)
    frag = Fragmenter(1, datagram_size)
    reasm = Reassembler(ReassemblerConfig(max_frame_bytes=frame_bytes, max_total_bytes=frame_bytes))
    frames = datagrams = 0
    t_frag = t_reasm = 0.0
    seq = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        dgs = frag.fragment(frame, seq)
        t1 = time.perf_counter()
        done = None
        for d in dgs:
            ev = reasm.receive(d, 0.0)
            if ev:
                done = ev[0]
        t2 = time.perf_counter()
        if not isinstance(done, FrameComplete) or done.data != frame:
            raise RuntimeError("reassembly failed in the benchmark")
        t_frag += t1 - t0
        t_reasm += t2 - t1
        frames += 1
        datagrams += len(dgs)
        seq += 1
    total = t_frag + t_reasm
    return {
        "datagram_B": datagram_size,
        "frame_MB": frame_bytes / 1e6,
        "frames": frames,
        "datagrams": datagrams,
        "datagrams_s": datagrams / total,
        "Gbit_s": frames * frame_bytes * 8 / total / 1e9,
        "frag_Gbit_s": frames * frame_bytes * 8 / t_frag / 1e9,
        "reasm_Gbit_s": frames * frame_bytes * 8 / t_reasm / 1e9,
        ">=1_Gbit_s": frames * frame_bytes * 8 / total / 1e9 >= 1.0,
    }


def encode_vs_compute(repeats: int) -> list[dict]:
    import torch

    from common.codec import CodecConfig, FrameEncoder
    from common.compression import CompressionConfig
    from common.model import build_model

    model = build_model("nano")
    inputs = model.example_inputs(seed=0)
    meta = inputs.meta.to_wire()
    rows = []
    for precision in ("fp32", "fp16", "fp8"):
        model.run_local(inputs, split=1, precision=precision)  # warm-up (fp16/fp8 copies)
        local = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            feats = model.run_local(inputs, split=1, precision=precision)
            local.append(time.perf_counter() - t0)
        local_ms = statistics.median(local) * 1e3
        for threads in (1, 2):
            cfg = CodecConfig(compression=CompressionConfig(threads=threads))
            enc_t = []
            with FrameEncoder(cfg) as enc:
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    frame = enc.encode(
                        feats, vehicle_id=1, seq=0, capture_time=0.0, send_time=0.0, meta=meta
                    )
                    enc_t.append(time.perf_counter() - t0)
            enc_ms = statistics.median(enc_t) * 1e3
            rows.append(
                {
                    "precision": precision,
                    "frame_MB": len(frame.data) / 1e6,
                    "local_ms": local_ms,
                    "torch_threads": torch.get_num_threads(),
                    "codec_threads": threads,
                    "encode_ms": enc_ms,
                    "compress_ms": frame.timings.compress_s * 1e3,
                    "encode_below_local": enc_ms < local_ms,
                }
            )
    return rows


def run(
    json_out: Path | None = None,
    frame_mb: float = 4.0,
    seconds: float = 2.0,
    repeats: int = 5,
    skip_model: bool = False,
) -> list[dict]:
    rows = [throughput(int(frame_mb * 1e6), size, seconds) for size in DATAGRAM_SIZES]
    emit("bench fragments: fragment + reassemble in one process", rows, None)
    enc_rows = [] if skip_model else encode_vs_compute(repeats)
    if enc_rows:
        emit("bench fragments: nano split 1, codec encode (clip, zlib-6) vs local", enc_rows, None)
    if json_out is not None:
        payload = {
            "benchmark": "bench fragments",
            "machine": machine(),
            "rows": rows,
            "encode_vs_compute": enc_rows,
            "codec": "clip 10/90, zlib level 6, default chunking",
        }
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(payload, indent=2))
    return rows + enc_rows
