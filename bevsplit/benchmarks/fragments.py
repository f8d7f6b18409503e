"""Benchmark of fragmentation + reassembly, and of the codec's encode time against local compute.

Throughput: one process fragments encoded-frame-sized byte strings into datagrams of 1200, 1400
and 8190 bytes and feeds them, in order, into a :class:`~common.wire.fragments.Reassembler` (no
sockets: the sans-IO cores only); datagrams/s and Gbit/s of frame bytes. Each size is measured
without and with authentication (``auth``: every datagram signed when cut, and its format and tag
checked before it is reassembled, as the nodes' protocols do: one core does both ends here).
Target: at least 1 Gbit/s, authenticated too.

MAC cost: microseconds per tag of one 1400-byte datagram for the constructions the standard library
offers (:mod:`common.wire.auth` says which is used and why): HMAC-SHA256/128 from copied inner and
outer states (used), through ``hmac.digest`` and through a copied ``hmac.new`` object; keyed
BLAKE2b-128 (a copied keyed state, and one call); keyed BLAKE2s-128. Rounds are interleaved and
the best is kept, so that load on a shared machine shows less.

Encode vs compute: a model's (``nano`` by default) local part for split 1 (``run_local``) against the
codec's encode time for the same frame, per precision, for the default codec (``CodecConfig()``:
clip 10/90 + zstd level 1), the default with the byte-shuffle filter, and the paper-like setting
(clip 10/90 + zlib level 6), with one and two compression threads: per-step times (prepare, clip,
quantize, compress, pack), total, frame size and ratio. Target: encode time below local compute
time (column ``encode_below_local``).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import statistics
import time
from pathlib import Path

import torch

from bevsplit.benchmarks.report import emit, machine, write_json
from common.codec.compression import CompressionConfig
from common.codec.frame import CodecConfig, FrameEncoder
from common.perception.model import build_model
from common.wire.auth import TAG_BYTES, DatagramKey, Direction, KeyPair
from common.wire.fragments import (
    DEFAULT_DATAGRAM_BYTES,
    MAX_DATAGRAM_BYTES,
    PART_OVERHEAD_BYTES,
    Fragmenter,
    FrameComplete,
    Reassembler,
    ReassemblerConfig,
    parse_datagram,
)

DATAGRAM_SIZES = (1200, DEFAULT_DATAGRAM_BYTES, MAX_DATAGRAM_BYTES)
#: The benchmark's key (any 32 bytes: the cost does not depend on it).
_KEY = bytes(range(32))


def reassembler_config_for(frag: Fragmenter, frame_bytes: int) -> ReassemblerConfig:
    """Bounds that hold exactly one frame of ``frame_bytes`` as ``frag`` cuts it.

    The reassembler charges each stored fragment its payload plus ``PART_OVERHEAD_BYTES`` of
    bookkeeping against ``max_total_bytes``, so one frame costs more than its length.
    """
    held = frame_bytes + frag.count(frame_bytes) * PART_OVERHEAD_BYTES
    return ReassemblerConfig(max_frame_bytes=frame_bytes, max_total_bytes=held)


def throughput(frame_bytes: int, datagram_size: int, seconds: float, auth: bool = False) -> dict:
    frame = os.urandom(frame_bytes)
    keys = KeyPair.from_psk(_KEY) if auth else None
    frag = Fragmenter(1, datagram_size, keys.up if keys is not None else None)
    reasm = Reassembler(reassembler_config_for(frag, frame_bytes))
    verify = keys.up.verify if keys is not None else None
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
            # The protocols' verify step (format and tag), then reassembly.
            parsed = parse_datagram(d)
            if verify is not None and not (parsed.tagged and verify(d)):
                raise RuntimeError("a datagram did not verify in the benchmark")
            ev = reasm.receive_parsed(parsed, 0.0)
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
        "auth": auth,
        "frame_MB": frame_bytes / 1e6,
        "frames": frames,
        "datagrams": datagrams,
        "datagrams_s": datagrams / total,
        "Gbit_s": frames * frame_bytes * 8 / total / 1e9,
        "frag_Gbit_s": frames * frame_bytes * 8 / t_frag / 1e9,
        "reasm_Gbit_s": frames * frame_bytes * 8 / t_reasm / 1e9,
        ">=1_Gbit_s": frames * frame_bytes * 8 / total / 1e9 >= 1.0,
    }


def _hmac_copy(key: bytes):
    base = hmac.new(key, digestmod="sha256")

    def tag(msg: bytes) -> bytes:
        h = base.copy()
        h.update(msg)
        return h.digest()[:TAG_BYTES]

    return tag


def _blake2b_copy(key: bytes):
    base = hashlib.blake2b(key=key, digest_size=TAG_BYTES)

    def tag(msg: bytes) -> bytes:
        h = base.copy()
        h.update(msg)
        return h.digest()

    return tag


#: name -> tag function of a key (made once per key, as a node would).
MAC_CONSTRUCTIONS = {
    "hmac-sha256/128 (states copied, used)": lambda k: (
        DatagramKey(k, Direction.VEHICLE_TO_CLOUD).tag
    ),
    "blake2b-128 keyed (state copied)": _blake2b_copy,
    "blake2b-128 keyed (one call)": lambda k: (
        lambda m: hashlib.blake2b(m, key=k, digest_size=TAG_BYTES).digest()
    ),
    "hmac-sha256/128 (hmac.digest)": lambda k: lambda m: hmac.digest(k, m, "sha256")[:TAG_BYTES],
    "hmac-sha256/128 (hmac.new copied)": _hmac_copy,
    "blake2s-128 keyed": lambda k: (
        lambda m: hashlib.blake2s(m, key=k, digest_size=TAG_BYTES).digest()
    ),
}


def mac_cost(seconds: float, datagram_size: int = DEFAULT_DATAGRAM_BYTES) -> list[dict]:
    """Microseconds per tag of one ``datagram_size``-byte datagram, per construction: the best of
    five interleaved rounds (of at least 100 tags each) in about ``seconds`` in all."""
    msg = os.urandom(datagram_size - TAG_BYTES)
    tags = {name: make(_KEY) for name, make in MAC_CONSTRUCTIONS.items()}
    best = dict.fromkeys(tags, math.inf)
    budget = max(seconds / 5 / len(tags), 1e-3)
    for _ in range(5):
        for name, tag in tags.items():
            n = 0
            start = time.perf_counter()
            while (elapsed := time.perf_counter() - start) < budget or n < 100:
                for _ in range(100):
                    tag(msg)
                n += 100
            best[name] = min(best[name], elapsed / n)
    return [
        {
            "mac": name,
            "datagram_B": datagram_size,
            "us_per_datagram": t * 1e6,
            "Gbit_s_one_core": datagram_size * 8 / t / 1e9,
        }
        for name, t in best.items()
    ]


ENCODE_SETTINGS: tuple[tuple[str, str], ...] = (
    ("default", "CodecConfig(): clip 10/90 + zstd-1, no filter"),
    ("default+shuffle", "clip 10/90 + zstd-1 + byte shuffle"),
    ("paper-like", "clip 10/90 + zlib-6"),
)


def _encode_config(setting: str, threads: int) -> CodecConfig:
    if setting == "default":
        return (
            CodecConfig()
            if threads == 1
            else CodecConfig(compression=CompressionConfig(threads=threads))
        )
    if setting == "default+shuffle":
        return CodecConfig(compression=CompressionConfig(filter="shuffle", threads=threads))
    if setting == "paper-like":
        return CodecConfig(compression=CompressionConfig("zlib", 6, threads=threads))
    raise ValueError(f"unknown encode setting {setting!r}")


def encode_vs_compute(
    repeats: int, thread_counts: tuple[int, ...] = (1, 2), model_name: str = "nano"
) -> list[dict]:
    """Per precision: ``model_name``'s split-1 local compute and the encode of its frame, per
    setting.

    Every repetition runs the local part once and then every encoder once, so that a change of
    load on a shared machine affects both sides alike; medians are reported (per-step times are
    those of the median encode).
    """
    model = build_model(model_name)
    inputs = model.example_inputs(seed=0)
    meta = inputs.meta.to_wire()
    cells = [(name, th) for name, _ in ENCODE_SETTINGS for th in thread_counts]
    rows = []
    for precision in ("fp32", "fp16", "fp8"):
        feats = model.run_local(inputs, split=1, precision=precision)  # warm-up (fp16/fp8 copies)
        encoders_cfg = {c: _encode_config(*c) for c in cells}
        encoders = {c: FrameEncoder(cfg) for c, cfg in encoders_cfg.items()}
        local: list[float] = []
        frames: dict = {c: [] for c in cells}
        try:
            for _ in range(max(1, repeats)):
                t0 = time.perf_counter()
                feats = model.run_local(inputs, split=1, precision=precision)
                local.append(time.perf_counter() - t0)
                for c, enc in encoders.items():
                    t0 = time.perf_counter()
                    frame = enc.encode(
                        feats, vehicle_id=1, seq=0, capture_time=0.0, send_time=0.0, meta=meta
                    )
                    frames[c].append((time.perf_counter() - t0, frame))
        finally:
            for enc in encoders.values():
                enc.close()
        local_ms = statistics.median(local) * 1e3
        for (name, threads), runs in frames.items():
            runs.sort(key=lambda r: r[0])
            enc_s, frame = runs[len(runs) // 2]
            t = frame.timings
            rows.append(
                {
                    "model": model_name,
                    "precision": precision,
                    "setting": name,
                    "codec": encoders_cfg[(name, threads)].compression.label,
                    "codec_threads": threads,
                    "torch_threads": torch.get_num_threads(),
                    "raw_MB": frame.raw_bytes / 1e6,
                    "frame_MB": len(frame.data) / 1e6,
                    "ratio": frame.raw_bytes / len(frame.data),
                    "prepare_ms": t.prepare_s * 1e3,
                    "clip_ms": t.clip_s * 1e3,
                    "quantize_ms": t.quantize_s * 1e3,
                    "compress_ms": t.compress_s * 1e3,
                    "pack_ms": t.pack_s * 1e3,
                    "encode_ms": enc_s * 1e3,
                    "local_ms": local_ms,
                    "encode_below_local": enc_s * 1e3 < local_ms,
                }
            )
    return rows


def run(
    json_out: Path | None = None,
    frame_mb: float = 4.0,
    seconds: float = 2.0,
    repeats: int = 5,
    skip_model: bool = False,
    model: str = "nano",
) -> list[dict]:
    rows = [
        throughput(int(frame_mb * 1e6), size, seconds, auth)
        for size in DATAGRAM_SIZES
        for auth in (False, True)
    ]
    emit("bench fragments: fragment + reassemble in one process (auth: sign + verify)", rows, None)
    macs = mac_cost(seconds)
    emit(f"bench fragments: MAC cost per {DEFAULT_DATAGRAM_BYTES}-byte datagram", macs, None)
    enc_rows = [] if skip_model else encode_vs_compute(repeats, model_name=model)
    if enc_rows:
        compact = [
            {
                "prec": r["precision"],
                "setting": r["setting"],
                "codec": r["codec"],
                "thr": r["codec_threads"],
                "frame_MB": r["frame_MB"],
                "ratio": r["ratio"],
                "clip_ms": r["clip_ms"],
                "quant_ms": r["quantize_ms"],
                "comp_ms": r["compress_ms"],
                "other_ms": r["prepare_ms"] + r["pack_ms"],
                "enc_ms": r["encode_ms"],
                "local_ms": r["local_ms"],
                "target_met": r["encode_below_local"],
            }
            for r in enc_rows
        ]
        threads = enc_rows[0]["torch_threads"]
        emit(
            f"bench fragments: {model} split 1, encode vs local compute (torch {threads} threads; "
            "target: enc_ms < local_ms)",
            compact,
            None,
        )
    if json_out is not None:
        payload = {
            "benchmark": "bench fragments",
            "machine": machine(),
            "rows": rows,
            "mac_cost": macs,
            "encode_vs_compute": enc_rows,
            "encode_settings": dict(ENCODE_SETTINGS),
        }
        write_json(json_out, payload)
    return rows + enc_rows
