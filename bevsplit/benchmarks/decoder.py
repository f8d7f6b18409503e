"""Benchmark of the frame decoder's peak memory against ``FrameLimits.max_raw_bytes``.

For every precision (fp32, fp16, fp8) x codec (none, zlib, zstd, lz4), frames at the limit,
valid and adversarial, are decoded under ``tracemalloc`` (which sees what Python, numpy and the
codec bindings allocate: the output, the chunk scratch buffers and every ``bytes`` a codec
returns; not libzstd's or zlib's internal state of a few hundred kB). The peak is reported in MB
and as a multiple of ``max_raw_bytes`` (target: at most 2x), with the outcome (``ok`` or the drop
reason); a second, untraced decode gives the time and the growth of the process's peak RSS
(Linux: reset through ``/proc/self/clear_refs``), which sees every allocator, torch's and the
codec libraries' included, but only pages actually written, and is a lower bound: memory the
allocator kept from an earlier case is reused without growing the RSS.

Cases (``max_raw_bytes`` = R; a frame "at the limit" decodes to R bytes of float32):

- ``valid``: seeded normal values, encoded by :class:`FrameEncoder` (no clipping, level 1),
  default 1 MiB chunks (or the largest allowed if smaller);
- ``valid_big_chunks``: the same with the largest chunk the limits allow (R / 4): the worst case
  for a chunk's temporaries;
- ``all_zero``: zeros at the limit (compress to almost nothing: 2 kB for 16 Mi fp8 elements in
  zstd);
- ``many_chunks``: zeros at the limit in 4 KiB chunks (thousands of chunks: per-chunk overhead);
- ``bad_last_chunk``: a valid frame whose last chunk is corrupt (the whole tensor is decoded
  before the refusal; ``none``: the last value is a NaN);
- ``declared_huge``: the issue's 265-byte frame: a tensor at the limit whose chunks are all 0
  bytes long;
- ``huge_floor_chunks``: the same with every chunk as short as its codec allows, filled with junk;
- ``over_limit``: all-zero chunks of a tensor that decodes to 4 R (for fp8 the issue's 2.3 kB
  frame of 64 Mi elements at R = 64 MiB).

Frames are crafted with a valid CRC so that the decoder reaches the header and the chunks.
"""

from __future__ import annotations

import gc
import struct
import sys
import time
import tracemalloc
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from bevsplit.benchmarks.report import emit
from common.codec.compression import CompressionConfig, Compressor
from common.codec.frame import (
    MAGIC,
    VERSION,
    CodecConfig,
    FrameDecodeError,
    FrameDecoder,
    FrameEncoder,
    FrameLimits,
)

PRECISIONS = ("fp32", "fp16", "fp8")
CODECS = ("none", "zlib", "zstd", "lz4")
CASES = (
    "valid",
    "valid_big_chunks",
    "all_zero",
    "many_chunks",
    "bad_last_chunk",
    "declared_huge",
    "huge_floor_chunks",
    "over_limit",
)
ITEMSIZE = {"fp32": 4, "fp16": 2, "fp8": 1}
WIRE_DTYPE = {"fp32": "float32", "fp16": "float16", "fp8": "float8_e4m3fn"}
MIN_CHUNK = 4 << 10
DEFAULT_CHUNK = 1 << 20
VEHICLE = 7
_META = msgpack.packb({"scene": "bench"}, use_bin_type=True)
# The fewest bytes each codec needs per raw byte count (the decoder's floor, restated here so
# that the crafted frames do not depend on the decoder under test).
_FLOORS = {
    "zlib": lambda r: 6 + r // 1032,
    "zstd": lambda r: 6 + 4 * -(-r // (128 << 10)),
    "lz4": lambda r: max(1, r // 256),
}


class _Feats:
    """The fields of ``SplitFeatures`` the encoder reads."""

    def __init__(self, tensor: np.ndarray) -> None:
        self.split = 1
        self.precision = "fp32"
        self.tensors = {"x": tensor}
        self.scales: dict[str, float] = {}


def crc_frame(header: dict[str, Any], payload: bytes, vehicle: int = VEHICLE) -> bytes:
    """A frame with this header map and payload, and a valid CRC32."""
    hb = msgpack.packb(header, use_bin_type=True)
    body = struct.pack(">4sBBHIIQ", MAGIC, VERSION, 0, 0, vehicle, len(hb), len(payload))
    body += hb + payload
    return body + struct.pack(">I", zlib.crc32(body))


def crafted_frame(
    precision: str,
    codec: str,
    elements: int,
    chunk: int,
    chunks: list[bytes],
    *,
    scale: float = 1.0,
    declared_sizes: list[int] | None = None,
) -> bytes:
    """A one-tensor frame (shape ``[elements]``) with these compressed chunks.

    ``declared_sizes`` overrides the chunk table (a header that lies about its chunks).
    """
    sizes = declared_sizes if declared_sizes is not None else [len(c) for c in chunks]
    header = {
        "vehicle": VEHICLE,
        "seq": 1,
        "capture_t": 0.0,
        "send_t": 0.0,
        "split": 1,
        "precision": precision,
        "codec": codec,
        "level": None,
        "filter": "none",
        "chunk": chunk,
        "clip_pct": None,
        "tensors": [
            {
                "name": "x",
                "dtype": WIRE_DTYPE[precision],
                "shape": [elements],
                "scale": scale,
                "clip": None,
                "offset": 0,
                "length": sum(sizes),
                "chunks": sizes,
            }
        ],
        "meta": _META,
    }
    return crc_frame(header, b"".join(chunks))


def _one(codec: str, raw: bytes) -> bytes:
    """``raw`` as one compressed chunk (whatever its size)."""
    chunk = max(MIN_CHUNK, -(-len(raw) // 4) * 4)
    level = 1 if codec != "lz4" else None
    with Compressor(CompressionConfig(codec=codec, level=level, chunk_bytes=chunk)) as comp:
        (c,) = comp.compress(memoryview(raw))
    return c


def zero_frame(precision: str, codec: str, elements: int, chunk: int) -> bytes:
    """All-zero values in chunks of ``chunk`` raw bytes (identical chunks compressed once)."""
    raw_len = elements * ITEMSIZE[precision]
    full, rest = divmod(raw_len, chunk)
    chunks = []
    if full:
        chunks += [_one(codec, bytes(chunk)) if codec != "none" else bytes(chunk)] * full
    if rest:
        chunks.append(_one(codec, bytes(rest)) if codec != "none" else bytes(rest))
    return crafted_frame(precision, codec, elements, chunk, chunks)


def _chunk_for(limit: int, wanted: int) -> int:
    """``wanted`` or the largest chunk the limits allow (a quarter of the limit), as a multiple
    of 4 and at least 4 KiB."""
    return max(MIN_CHUNK, min(wanted, limit // 4) // 4 * 4)


def encoded_frame(precision: str, codec: str, values: np.ndarray, chunk: int, limit: int) -> bytes:
    level = 1 if codec in ("zlib", "zstd") else None
    comp = CompressionConfig(codec=codec, level=level, chunk_bytes=chunk)
    cfg = CodecConfig(clip=None, compression=comp, limits=FrameLimits(max_raw_bytes=limit))
    with FrameEncoder(cfg) as enc:
        return enc.encode(
            _Feats(values),
            vehicle_id=VEHICLE,
            seq=1,
            capture_time=0.0,
            send_time=0.0,
            meta={"scene": "bench"},
            precision=precision,
        ).data


def corrupt_last_chunk(frame: bytes, codec: str) -> bytes:
    """The frame with one byte after its last chunk's data (declared in the chunk table, so only
    decompressing that chunk finds it); ``none``: its last value made a NaN instead."""
    body = bytearray(frame[:-4])
    hlen = struct.unpack_from(">I", body, 12)[0]
    header = msgpack.unpackb(bytes(body[24 : 24 + hlen]))
    if codec == "none":
        nan = {"fp32": b"\x00\x00\xc0\x7f", "fp16": b"\x00\x7e", "fp8": b"\x7f"}
        poison = nan[header["precision"]]
        body[len(body) - len(poison) :] = poison
        return bytes(body) + struct.pack(">I", zlib.crc32(body))
    last = header["tensors"][-1]
    last["chunks"][-1] += 1
    last["length"] += 1
    return crc_frame(header, bytes(body[24 + hlen :]) + b"\x00")


def frame_for(case: str, precision: str, codec: str, limit: int, values: np.ndarray) -> bytes:
    elements = limit // 4  # decodes to exactly the limit as float32
    raw_len = elements * ITEMSIZE[precision]
    if case == "valid":
        return encoded_frame(precision, codec, values, _chunk_for(limit, DEFAULT_CHUNK), limit)
    if case == "valid_big_chunks":
        return encoded_frame(precision, codec, values, _chunk_for(limit, 1 << 62), limit)
    if case == "all_zero":
        return zero_frame(precision, codec, elements, _chunk_for(limit, DEFAULT_CHUNK))
    if case == "many_chunks":
        return zero_frame(precision, codec, elements, MIN_CHUNK)
    if case == "bad_last_chunk":
        chunk = _chunk_for(limit, DEFAULT_CHUNK)
        return corrupt_last_chunk(encoded_frame(precision, codec, values, chunk, limit), codec)
    chunk = _chunk_for(limit, 1 << 62)
    count = -(-raw_len // chunk)
    if case == "declared_huge":
        return crafted_frame(precision, codec, elements, chunk, [b""] * count)
    if case == "huge_floor_chunks":
        if codec == "none":
            return crafted_frame(precision, codec, elements, chunk, [b""] * count)
        rng = np.random.default_rng(1)
        sizes = [chunk] * (raw_len // chunk) + ([raw_len % chunk] if raw_len % chunk else [])
        junk = [rng.integers(0, 256, _FLOORS[codec](s), np.uint8).tobytes() for s in sizes]
        return crafted_frame(precision, codec, elements, chunk, junk)
    if case == "over_limit":
        return zero_frame(precision, codec, 4 * elements, chunk)
    raise ValueError(f"unknown case {case!r}")


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise OSError(f"no {field} in /proc/self/status")


def _rss_peak_reset() -> int | None:
    """Reset the process's peak RSS (Linux: ``clear_refs`` 5) and return the current RSS; None
    where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_bytes("VmRSS")
    except OSError:
        return None


def measure(decoder: FrameDecoder, data: bytes) -> tuple[str, int, float, int | None]:
    """(outcome, tracemalloc peak bytes, seconds and RSS peak growth of an untraced decode)."""

    def once() -> str:
        try:
            decoder.decode(data)
        except FrameDecodeError as exc:
            return exc.reason
        except Exception as exc:  # what the decoder must never let out
            return f"ESCAPED {type(exc).__name__}"
        return "ok"

    tracemalloc.start()  # the decoded frame is freed by reference counting, before the stop
    try:
        outcome = once()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    base = _rss_peak_reset()
    t0 = time.perf_counter()
    once()
    seconds = time.perf_counter() - t0
    rss = None if base is None else max(0, _status_bytes("VmHWM") - base)
    return outcome, peak, seconds, rss


def run(
    json_out: Path | None = None,
    max_raw_mb: float = 64.0,
    precisions: tuple[str, ...] = PRECISIONS,
    codecs: tuple[str, ...] = CODECS,
    cases: tuple[str, ...] = CASES,
) -> list[dict]:
    limit = max(MIN_CHUNK * 4, int(max_raw_mb * (1 << 20)) // 16 * 16)
    decoder = FrameDecoder(FrameLimits(max_raw_bytes=limit))
    values = np.random.default_rng(0).standard_normal(limit // 4).astype(np.float32)
    rows: list[dict] = []
    for precision in precisions:
        for codec in codecs:
            for case in cases:
                try:
                    data = frame_for(case, precision, codec, limit, values)
                except Exception as exc:  # e.g. a header over its limit: say so, measure the rest
                    rows.append(
                        _row(precision, codec, case, 0, f"not built: {exc}", 0, 0.0, None, limit)
                    )
                    continue
                outcome, peak, seconds, rss = measure(decoder, data)
                rows.append(
                    _row(precision, codec, case, len(data), outcome, peak, seconds, rss, limit)
                )
                del data
            gc.collect()  # once per codec: a collection takes 0.1 s once torch is loaded
            print(f"[bench decoder] {precision} {codec} done", file=sys.stderr, flush=True)
    decoder.close()
    worst = max((r["peak_x"] for r in rows), default=0.0)
    emit(
        f"bench decoder: decode peak memory (tracemalloc) vs max_raw_bytes = {limit / 2**20:g} MiB",
        rows,
        json_out,
        {
            "max_raw_bytes": limit,
            "target_peak_x": 2.0,
            "worst_peak_x": worst,
            "escaped": [r for r in rows if r["outcome"].startswith("ESCAPED")],
            "measure": "peak_*: tracemalloc peak of one decode (Python, numpy and codec-binding "
            "allocations; not torch's or the codec libraries' own); rss_*: growth of the "
            "process's peak RSS over a second, untraced decode (Linux clear_refs; pages "
            "touched, so an allocation never written does not count; a lower bound, since memory "
            "the allocator kept from an earlier case is reused unseen); ms: that decode",
            "cases": {
                "valid": "seeded normal values at the limit, 1 MiB chunks",
                "valid_big_chunks": "the same with the largest allowed chunks (limit / 4)",
                "all_zero": "zeros at the limit",
                "many_chunks": "zeros at the limit in 4 KiB chunks",
                "bad_last_chunk": "valid frame, last chunk corrupt (none: a NaN)",
                "declared_huge": "a tensor at the limit, every chunk 0 bytes (the issue's "
                "265-byte frame)",
                "huge_floor_chunks": "a tensor at the limit, chunks at the codec's size floor, "
                "junk",
                "over_limit": "zeros, a tensor decoding to 4x the limit (fp8: the issue's "
                "2.3 kB frame)",
            },
        },
    )
    return rows


def _row(
    precision: str,
    codec: str,
    case: str,
    frame_bytes: int,
    outcome: str,
    peak: int,
    seconds: float,
    rss: int | None,
    limit: int,
) -> dict[str, Any]:
    return {
        "precision": precision,
        "codec": codec,
        "case": case,
        "frame_B": frame_bytes,
        "outcome": outcome,
        "peak_MB": peak / 1e6,
        "peak_x": peak / limit,
        "rss_MB": None if rss is None else rss / 1e6,
        "rss_x": None if rss is None else rss / limit,
        "ms": seconds * 1e3,
    }
