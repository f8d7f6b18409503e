"""Bounded decoding (issue 11, finding 5): one regression test per finding, and a fuzz of
:class:`FrameDecoder` asserting that only :class:`FrameDecodeError` escapes and that the decode's
``tracemalloc`` peak stays within twice ``max_raw_bytes``."""

from __future__ import annotations

import struct
import tracemalloc
import zlib

import lz4.block
import msgpack
import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bevsplit.benchmarks.decoder import (
    corrupt_last_chunk,
    crafted_frame,
    crc_frame,
    encoded_frame,
    zero_frame,
)
from common.codec.compression import (
    CODECS,
    CompressionError,
    check_chunk,
    decompress_chunk,
    min_compressed_bytes,
)
from common.codec.frame import FrameDecodeError, FrameDecoder, FrameEncodeError, FrameLimits
from common.codec.quantization import fp8_table, fp8_to_float32
from common.quote import quote

MiB = 1 << 20
PRECISIONS = ("fp32", "fp16", "fp8")


def decode_traced(decoder: FrameDecoder, data: bytes):
    """(decoded frame or the FrameDecodeError, tracemalloc peak bytes of the decode)."""
    tracemalloc.start()
    try:
        try:
            result = decoder.decode(data)
        except FrameDecodeError as exc:
            result = exc
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return result, peak


def reason(decoder: FrameDecoder, data: bytes) -> str:
    with pytest.raises(FrameDecodeError) as info:
        decoder.decode(data)
    assert len(str(info.value)) < 400
    return info.value.reason


def small_frame(codec: str = "zstd", precision: str = "fp32", elements: int = 6000) -> bytes:
    values = np.random.default_rng(3).standard_normal(elements).astype(np.float32)
    return encoded_frame(precision, codec, values, 4096, 1 << 30)


def split_frame(data: bytes) -> tuple[dict, bytes]:
    hlen = struct.unpack_from(">I", data, 12)[0]
    return msgpack.unpackb(data[24 : 24 + hlen]), data[24 + hlen : -4]


# --- finding: the output was allocated from the declared length before any chunk was checked ---


def test_the_265_byte_frame_allocates_nothing():
    """The issue's frame: 265 bytes declaring 1 GiB at the default limits, every chunk empty.
    Before: a 1 GiB buffer was allocated (1.2 s) before the first chunk failed."""
    data = crafted_frame("fp32", "zstd", 1 << 28, 64 * MiB, [b""] * 16)
    assert len(data) < 300
    result, peak = decode_traced(FrameDecoder(), data)
    assert isinstance(result, FrameDecodeError) and result.reason == "layout"
    assert "chunks[0] is 0 bytes" in result.detail
    assert peak < 64 << 10, peak


@pytest.mark.parametrize("codec", ["zlib", "zstd", "lz4"])
def test_a_huge_tensor_needs_the_bytes_its_codec_needs(codec):
    """Chunks must be at least the codec's smallest encoding of their raw size: one byte short of
    it is refused from the table alone; junk of that size fails before allocation where the
    codec has a header to check (zlib, zstd) and within the bound otherwise (lz4)."""
    limits = FrameLimits(max_raw_bytes=16 * MiB)
    chunk, count = 4 * MiB, 4  # fp32: 4 chunks of 4 MiB decode to the 16 MiB limit
    floor = min_compressed_bytes(codec, chunk)
    short = crafted_frame("fp32", codec, 4 * MiB, chunk, [b"\x00" * (floor - 1)] * count)
    result, peak = decode_traced(FrameDecoder(limits), short)
    assert result.reason == "layout" and peak < 64 << 10
    junk = np.random.default_rng(0).integers(0, 256, floor, np.uint8).tobytes()
    at_floor = crafted_frame("fp32", codec, 4 * MiB, chunk, [junk] * count)
    result, peak = decode_traced(FrameDecoder(limits), at_floor)
    assert result.reason == "decompress"
    assert peak < (64 << 10 if codec != "lz4" else 2 * limits.max_raw_bytes), peak


def test_a_tensor_over_the_limit_allocates_nothing():
    data = crafted_frame("fp32", "none", 1 << 30, 64 * MiB, [b""] * 64)
    result, peak = decode_traced(FrameDecoder(), data)
    assert result.reason == "raw_too_large" and peak < 64 << 10


# --- finding: zero-length chunks passed ---


@pytest.mark.parametrize("codec", CODECS)
def test_zero_length_chunks_are_refused(codec):
    header, payload = split_frame(small_frame(codec))
    t = header["tensors"][0]
    assert len(t["chunks"]) >= 3
    first = t["chunks"][0]
    t["chunks"][0] = 0
    t["length"] -= first
    payload = payload[first:]
    for later in header["tensors"][1:]:
        later["offset"] -= first
    data = crc_frame(header, payload)
    assert reason(FrameDecoder(), data) == "layout"
    with pytest.raises(CompressionError):
        check_chunk(codec, b"", 4096)


@pytest.mark.parametrize("codec", ["zlib", "zstd", "lz4"])
def test_the_size_floor_is_below_what_the_codec_reaches(codec):
    """The floor refuses no real chunk: zeros at the codec's strongest level stay above it."""
    level = {"zlib": 9, "zstd": 22, "lz4": 12}[codec]
    for size in (4096, 1 * MiB + 4, 8 * MiB):
        raw = bytes(size)
        if codec == "zlib":
            c = zlib.compress(raw, level)
        elif codec == "zstd":
            c = zstandard.ZstdCompressor(level=level, write_content_size=True).compress(raw)
        else:
            c = lz4.block.compress(
                raw, mode="high_compression", compression=level, store_size=False
            )
        assert len(c) >= min_compressed_bytes(codec, size), (codec, size, len(c))
        assert decompress_chunk(codec, c, size) == raw


# --- finding: fp8 built an int64 temporary (2.3 kB frame peaked at 772 MiB, 12x a 64 MiB limit) ---


def test_the_all_zero_fp8_frame_of_the_issue_is_refused_without_allocating():
    """The issue's frame: 64 Mi fp8 zeros (2.3 kB of zstd) against a 64 MiB limit. It decodes to
    256 MiB of float32, four times the limit, so it is refused from the header."""
    limits = FrameLimits(max_raw_bytes=64 * MiB)
    data = zero_frame("fp8", "zstd", 64 * MiB, 16 * MiB)
    assert len(data) < 2500
    result, peak = decode_traced(FrameDecoder(limits), data)
    assert result.reason == "raw_too_large" and peak < 64 << 10


@pytest.mark.parametrize("precision", PRECISIONS)
def test_an_all_zero_frame_at_the_limit_peaks_within_2x(precision):
    """Zeros that decode to exactly the 64 MiB limit: accepted, and the decode's peak is at most
    twice the limit (output plus about one chunk) for every precision. Before: 12x for fp8."""
    limit = 64 * MiB
    data = zero_frame(precision, "zstd", limit // 4, 1 * MiB)
    assert len(data) < 64 << 10
    result, peak = decode_traced(FrameDecoder(FrameLimits(max_raw_bytes=limit)), data)
    assert not isinstance(result, FrameDecodeError), result
    x = result.tensors["x"]
    assert x.shape == (limit // 4,) and not x.any()
    assert peak <= 1.2 * limit, peak / limit  # the output (1x) and a 1 MiB chunk


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_largest_chunks_at_the_limit_peak_within_2x(codec, precision):
    """The worst case for temporaries: valid data in the largest chunks the limits allow."""
    limit = 4 * MiB
    values = np.random.default_rng(1).standard_normal(limit // 4).astype(np.float32)
    data = encoded_frame(precision, codec, values, limit // 4, limit)
    result, peak = decode_traced(FrameDecoder(FrameLimits(max_raw_bytes=limit)), data)
    assert not isinstance(result, FrameDecodeError), result
    assert peak <= 2 * limit, peak / limit


def test_fp8_conversion_has_no_large_temporary():
    bits = np.random.default_rng(2).integers(0, 256, 4 * MiB, np.uint8)
    bits[(bits & 0x7F) == 0x7F] = 0  # no NaN patterns
    tracemalloc.start()
    try:
        out = fp8_to_float32(bits, 0.5)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < out.nbytes + (512 << 10), peak / out.nbytes  # was 3x: int64 indices
    assert np.array_equal(out, fp8_table(0.5)[bits])


# --- finding: zstd chunks ignored the bytes after the first frame ---


def _with_last_chunk(data: bytes, new_last: bytes) -> bytes:
    header, payload = split_frame(data)
    t = header["tensors"][-1]
    old = t["chunks"][-1]
    t["chunks"][-1] = len(new_last)
    t["length"] += len(new_last) - old
    return crc_frame(header, payload[: len(payload) - old] + new_last)


@pytest.mark.parametrize("codec", ["zlib", "zstd", "lz4"])
def test_trailing_bytes_after_a_chunk_are_refused(codec):
    data = small_frame(codec)
    assert reason(FrameDecoder(), corrupt_last_chunk(data, codec)) == "decompress"
    header, payload = split_frame(data)
    last = payload[len(payload) - header["tensors"][-1]["chunks"][-1] :]
    for extra in (b"\x00", last, b"\x28\xb5\x2f\xfd" + b"\x00" * 8):
        assert reason(FrameDecoder(), _with_last_chunk(data, last + extra)) == "decompress"
    assert FrameDecoder().decode(_with_last_chunk(data, last)).header.seq == 1


def test_zstd_frames_need_their_content_size():
    data = small_frame("zstd")
    header, _ = split_frame(data)
    raw_last = header["tensors"][-1]["shape"][0] * 4 % 4096 or 4096
    plain = zstandard.ZstdCompressor(write_content_size=False).compress(bytes(raw_last))
    assert reason(FrameDecoder(), _with_last_chunk(data, plain)) == "decompress"


# --- finding: deep headers raised RecursionError (the error message formatted them with !r) ---


def _deep(depth: int) -> bytes:
    return b"\x91" * depth + b"\xc0"  # one-element arrays nested ``depth`` deep


@pytest.mark.parametrize("field", ["level", "precision", "seq", "capture_t", "clip_pct", "split"])
def test_a_deep_header_value_is_a_frame_decode_error(field):
    """About 1000 levels (the issue's 1,141-byte reply body nested that deep): within msgpack's
    own 1024-level stack, so the unpacker accepts it; the decoder refuses it by depth."""
    header, payload = split_frame(small_frame())
    hb = msgpack.packb(header, use_bin_type=True)
    marker = msgpack.packb(field) + msgpack.packb(header[field])
    assert hb.count(marker) == 1
    hb = hb.replace(marker, msgpack.packb(field) + _deep(1000))
    body = struct.pack(">4sBBHIIQ", b"BSFR", 2, 0, 0, 7, len(hb), len(payload)) + hb + payload
    data = body + struct.pack(">I", zlib.crc32(body))
    assert reason(FrameDecoder(), data) == "header_msgpack"
    assert reason(FrameDecoder(FrameLimits(max_depth=2000)), data) == "header_field"


def test_deep_meta_is_a_frame_decode_error():
    header, payload = split_frame(small_frame())
    header["meta"] = b"\x81\xa1k" + _deep(900)
    assert reason(FrameDecoder(), crc_frame(header, payload)) == "meta"


def test_quote_is_bounded_in_length_and_depth():
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    for value in (deep, "x" * 100_000, b"\xff" * 100_000, 1 << 100_000, {"k" * 999: deep},
                  list(range(10_000)), float("nan"), object()):  # fmt: skip
        text = quote(value)
        assert isinstance(text, str) and len(text) <= 80
    assert quote([1, [2, [3, [4, [5]]]]]) == "[1, [2, [3, <list of 2>]]]"
    assert quote("fp4") == "'fp4'" and quote(None) == "None"


def test_an_unexpected_error_inside_the_decoder_is_still_a_frame_decode_error(monkeypatch):
    from common.codec import frame as frame_module

    def boom(*_a, **_k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(frame_module, "dequantize_into", boom)
    assert reason(FrameDecoder(), small_frame("zlib", "fp16")) == "decoder_error"


# --- fuzz: only FrameDecodeError escapes, and the peak stays within 2 x max_raw_bytes ----------

_FUZZ_LIMITS = FrameLimits(max_header_bytes=8192, max_meta_bytes=1024, max_raw_bytes=256 << 10)
_FUZZ_SLACK = 256 << 10  # header objects, chunk views, the codecs' small state
_SEEDS = {
    (c, p): encoded_frame(p, c, np.random.default_rng(4).standard_normal(9000).astype(np.float32),
                          4096, 1 << 30)
    for c in CODECS for p in PRECISIONS
}  # fmt: skip


def _check(data: bytes) -> None:
    result, peak = decode_traced(FrameDecoder(_FUZZ_LIMITS), data)
    if isinstance(result, FrameDecodeError):
        assert result.reason != "decoder_error", result
        assert len(str(result)) < 400
    assert peak <= 2 * _FUZZ_LIMITS.max_raw_bytes + _FUZZ_SLACK, peak


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(st.binary(max_size=4096))
def test_fuzz_random_bytes(data):
    _check(data)
    _check(b"BSFR\x02\x00\x00\x00" + data)


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(
    seed=st.sampled_from(sorted(_SEEDS)),
    flips=st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=8),
)
def test_fuzz_mutated_valid_frames(seed, flips):
    body = bytearray(_SEEDS[seed][:-4])
    for pos, value in flips:
        body[pos % len(body)] = value
    _check(bytes(body) + struct.pack(">I", zlib.crc32(body)))


@settings(max_examples=250, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(
    seed=st.sampled_from(sorted(_SEEDS)),
    codec=st.sampled_from(CODECS),
    precision=st.sampled_from(PRECISIONS),
    shape=st.one_of(
        st.lists(st.integers(1, 200), min_size=1, max_size=3),
        st.lists(st.integers(1, 1 << 20), min_size=1, max_size=2),
    ),
    chunk=st.sampled_from([4096, 4100, 8192, 65536, 1 << 20, 64 << 20, 4097, 0]),
    sizes=st.one_of(st.none(), st.lists(st.integers(0, 5000), max_size=40)),
    payload_delta=st.integers(-3, 3),
)
def test_fuzz_chunk_tables(seed, codec, precision, shape, chunk, sizes, payload_delta):
    """Valid chunks under a header that lies: other codec, precision, shape, chunking, sizes."""
    header, payload = split_frame(_SEEDS[seed])
    header.update(codec=codec, precision=precision, chunk=chunk)
    t = header["tensors"][0]
    header["tensors"] = [t]
    t.update(
        shape=shape, dtype={"fp32": "float32", "fp16": "float16"}.get(precision, "float8_e4m3fn")
    )
    if precision != "fp8":
        t["scale"] = 1.0
    if sizes is not None:
        t["chunks"] = sizes
    t["length"] = sum(t["chunks"])
    payload = payload[: t["length"]].ljust(t["length"], b"\x00")
    if payload_delta > 0:
        payload += b"\x01" * payload_delta
    elif payload_delta < 0:
        payload = payload[:payload_delta]
    _check(crc_frame(header, payload))


def test_chunks_larger_than_a_quarter_of_the_limit_are_refused_on_both_sides():
    """A chunk's temporaries (two copies of it with lz4) must fit in half of the bound."""
    limit = 1 * MiB
    values = np.zeros(limit // 4, np.float32)
    with pytest.raises(FrameEncodeError, match="a quarter of max_raw_bytes"):
        encoded_frame("fp32", "lz4", values, limit // 2, limit)
    data = encoded_frame("fp32", "lz4", values, limit // 2, 4 * limit)  # fine at 4 MiB
    assert reason(FrameDecoder(FrameLimits(max_raw_bytes=limit)), data) == "layout"
    assert FrameDecoder(FrameLimits(max_raw_bytes=4 * limit)).decode(data).header.seq == 1
