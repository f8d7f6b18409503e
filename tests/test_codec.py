"""Feature frames: round trips, integrity, limits, bounded decoding and a fuzz of the parsers."""

from __future__ import annotations

import contextlib
import struct
import tracemalloc
import zlib
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.codec.clipping import ClipConfig
from common.codec.compression import (
    CODECS,
    FILTERS,
    CompressionConfig,
    CompressionError,
    Compressor,
    decompress_chunk,
    shuffle_bytes,
    unshuffle_into,
)
from common.codec.frame import (
    MAGIC,
    PREFIX_BYTES,
    VERSION,
    CodecConfig,
    FrameDecodeError,
    FrameDecoder,
    FrameEncodeError,
    FrameEncoder,
    FrameLimits,
    parse_header,
)
from common.codec.quantization import FP8_E4M3_MAX, FP16_MAX, fp8_to_float32, quantize
from common.perception.pipeline import split_features

KEY = b"k" * 32
META = {"scene": "synthetic", "timestamp_us": 1_700_000_000_000_000, "ego": [0.0, 1.0, 2.0]}


@dataclass
class Feats:
    """Stand-in with the fields of ``common.perception.model.SplitFeatures``."""

    split: int
    precision: str
    tensors: dict
    scales: dict = field(default_factory=dict)


def _feats(seed: int = 0, split: int = 2) -> Feats:
    g = torch.Generator().manual_seed(seed)
    return Feats(
        split,
        "fp32",
        {
            "x": torch.relu(torch.randn(6, 16, 20, 24, generator=g)),
            "c3": torch.randn(6, 8, 10, 12, generator=g) * 3,
        },
    )


def _encode(feats, precision="fp32", codec="zlib", clip=True, key=None, **kw):
    cfg = CodecConfig(
        clip=ClipConfig() if clip else None, compression=CompressionConfig(codec=codec, **kw)
    )
    with FrameEncoder(cfg, hmac_key=key) as enc:
        return enc.encode(
            feats,
            vehicle_id=7,
            seq=42,
            capture_time=100.25,
            send_time=100.5,
            meta=META,
            precision=precision,
        )


def _max_error_ok(got: torch.Tensor, ref: torch.Tensor, precision: str, scale: float) -> bool:
    err = (got - ref).abs()
    if precision == "fp32":
        return bool(torch.equal(got, ref))
    if precision == "fp16":  # round to nearest: half an ulp, 2**-11 relative
        return bool((err <= ref.abs() * 2.0**-11 + 2.0**-25).all())
    # e4m3: 3 mantissa bits -> 2**-4 relative; subnormal step 2**-9 (times the scale)
    return bool((err <= ref.abs() * 2.0**-4 + scale * 2.0**-10 + 1e-12).all())


@pytest.mark.parametrize("filt", FILTERS)
@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("precision", ["fp32", "fp16", "fp8"])
@pytest.mark.parametrize("clip", [True, False])
def test_round_trip_synthetic(codec, precision, clip, filt):
    feats = _feats()
    enc = _encode(feats, precision, codec, clip, filter=filt)
    dec = FrameDecoder().decode(enc.data)
    h = dec.header
    assert (h.vehicle_id, h.seq, h.split, h.precision, h.codec) == (7, 42, 2, precision, codec)
    assert h.filter == filt
    assert (h.capture_time, h.send_time) == (100.25, 100.5)
    assert h.meta == META
    assert list(dec.tensors) == ["x", "c3"]
    for entry in h.tensors:
        ref = feats.tensors[entry.name].float()
        if clip:
            assert entry.clip is not None
            ref = ref.clamp(*entry.clip)
        else:
            assert entry.clip is None
        got = dec.tensors[entry.name]
        assert got.dtype == torch.float32 and tuple(got.shape) == tuple(ref.shape)
        assert _max_error_ok(got, ref, precision, entry.scale), (entry.name, precision)
        if precision == "fp8":  # the range is used fully: the largest magnitude maps onto 448
            amax = ref.abs().max().item()
            assert entry.scale == pytest.approx(amax / FP8_E4M3_MAX)
    itemsize = {"fp32": 4, "fp16": 2, "fp8": 1}[precision]
    assert enc.raw_bytes == enc.float32_bytes // 4 * itemsize


def test_clipping_helps_compression():
    feats = _feats()
    on = _encode(feats, "fp32", "zlib", clip=True)
    off = _encode(feats, "fp32", "zlib", clip=False)
    assert len(on.data) < len(off.data)


def test_frame_prefix_layout():
    enc = _encode(_feats(), "fp16", "lz4")
    magic, version, kind, reserved, vid, hlen, plen = struct.unpack_from(">4sBBHIIQ", enc.data)
    assert (magic, version, kind, reserved, vid) == (MAGIC, 2, 0, 0, 7) and VERSION == 2
    assert PREFIX_BYTES == 24
    assert len(enc.data) == 24 + hlen + plen + 4
    assert zlib.crc32(enc.data[:-4]) == struct.unpack(">I", enc.data[-4:])[0]
    assert msgpack.unpackb(enc.data[24 : 24 + hlen])["precision"] == "fp16"


def test_fp8_input_is_dequantized_before_clipping():
    x = torch.linspace(-2, 2, 4096).reshape(4, 1024)
    scale = 2.0 / 448
    q = (x / scale).to(torch.float8_e4m3fn)
    feats = Feats(1, "fp8", {"f": q}, {"f": scale})
    dec = FrameDecoder().decode(_encode(feats, "fp32", "zstd", clip=False).data)
    assert torch.equal(dec.tensors["f"], q.float() * scale)


def test_constant_and_zero_tensors_round_trip():
    for value in (0.0, -1.5):
        feats = Feats(1, "fp32", {"k": torch.full((3, 5, 7), value)})
        for precision in ("fp32", "fp16", "fp8"):
            enc = _encode(feats, precision, "zlib")
            got = FrameDecoder().decode(enc.data).tensors["k"]
            assert torch.equal(got, torch.full((3, 5, 7), value)), (value, precision)
            if value == 0.0 and precision == "fp8":
                assert enc.header.tensors[0].scale == 1.0


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("clip", [True, False])
def test_non_finite_features_are_refused(bad, clip):
    x = torch.ones(4, 64)
    x[1, 3] = bad
    with pytest.raises(FrameEncodeError, match="NaN or infinite"):
        _encode(Feats(1, "fp32", {"x": x}), "fp16", "zlib", clip=clip)


def test_fp16_saturates_instead_of_overflowing():
    x = torch.tensor([[1e6, -1e6, 1.0, 70000.0]])
    got = FrameDecoder().decode(_encode(Feats(1, "fp32", {"x": x}), "fp16", clip=False).data)
    assert got.tensors["x"].tolist() == [[FP16_MAX, -FP16_MAX, 1.0, FP16_MAX]]


def test_multithreaded_compression_is_byte_identical():
    x = torch.randn(1, 600_000).clamp(-1, 1)
    feats = Feats(1, "fp32", {"x": x})
    kw = {"chunk_bytes": 64 << 10, "parallel_min_bytes": 1 << 20}
    one = _encode(feats, "fp32", "zstd", clip=False, threads=1, **kw)
    four = _encode(feats, "fp32", "zstd", clip=False, threads=4, **kw)
    assert one.data == four.data
    assert len(one.header.tensors[0].chunks) == 37
    assert torch.equal(FrameDecoder(threads=3).decode(four.data).tensors["x"], x)


# --- integrity ------------------------------------------------------------------------------------


def _reasons(data, decoder) -> str:
    with pytest.raises(FrameDecodeError) as info:
        decoder.decode(data)
    return info.value.reason


def test_crc_detects_corruption_anywhere():
    data = bytearray(_encode(_feats(), "fp16", "zlib").data)
    for pos in (30, len(data) // 2, len(data) - 5):
        bad = bytearray(data)
        bad[pos] ^= 0x01
        assert _reasons(bytes(bad), FrameDecoder()) == "bad_crc"


def test_hmac_policy():
    signed = _encode(_feats(), "fp8", "zstd", key=KEY).data
    plain = _encode(_feats(), "fp8", "zstd").data
    good = FrameDecoder(hmac_keys={7: KEY})
    assert good.decode(signed).header.vehicle_id == 7
    assert _reasons(signed, FrameDecoder(hmac_keys={7: b"x" * 32})) == "bad_hmac"
    assert _reasons(signed, FrameDecoder(hmac_keys={8: KEY})) == "unknown_vehicle"
    assert _reasons(plain, good) == "hmac_required"
    assert _reasons(signed, FrameDecoder()) == "no_hmac_key"
    tampered = bytearray(signed)
    tampered[40] ^= 0x80
    assert _reasons(bytes(tampered), good) == "bad_hmac"
    with pytest.raises(FrameEncodeError, match="16 bytes"):
        FrameEncoder(hmac_key=b"short")


# --- limits and crafted frames --------------------------------------------------------------------


def _frame(header: dict, payload: bytes, *, vid: int = 7, hlen_delta: int = 0) -> bytes:
    """A frame with an arbitrary header and a valid CRC (so the decoder reaches the header)."""
    hb = msgpack.packb(header, use_bin_type=True)
    body = struct.pack(">4sBBHIIQ", MAGIC, VERSION, 0, 0, vid, len(hb) + hlen_delta, len(payload))
    body += hb + payload
    return body + struct.pack(">I", zlib.crc32(body))


def _valid_header_and_payload(codec="zlib", precision="fp32"):
    enc = _encode(_feats(), precision, codec)
    hlen = struct.unpack_from(">I", enc.data, 12)[0]
    header = msgpack.unpackb(enc.data[24 : 24 + hlen])
    return header, enc.data[24 + hlen : -4]


def test_crafted_valid_frame_decodes():
    header, payload = _valid_header_and_payload()
    assert FrameDecoder().decode(_frame(header, payload)).header.seq == 42


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda h: h.update(extra=1), "header_field"),
        (lambda h: h.pop("seq"), "header_field"),
        (lambda h: h.update(vehicle=8), "header_field"),
        (lambda h: h.update(precision="fp4"), "header_field"),
        (lambda h: h.update(codec="brotli"), "header_field"),
        (lambda h: h.update(capture_t=float("nan")), "header_field"),
        (lambda h: h.update(split=999), "header_field"),
        (lambda h: h.update(meta=b"\xc1"), "meta"),
        (lambda h: h.update(meta=msgpack.packb([1, 2])), "meta"),
        (lambda h: h.update(meta=b"\x80" + b"\x00" * (20 << 10)), "meta"),
        (lambda h: h["tensors"][0].update(dtype="float16"), "dtype"),
        (lambda h: h["tensors"][0].update(shape=[0, 3]), "shape"),
        (lambda h: h["tensors"][0].update(shape=[2] * 7), "shape"),
        (lambda h: h["tensors"][0].update(shape=[1 << 20, 1 << 20]), "raw_too_large"),
        (lambda h: h["tensors"][0].update(offset=1), "layout"),
        (lambda h: h["tensors"][0].update(chunks=[1, 2]), "layout"),
        (lambda h: h["tensors"][1].update(name="x"), "header_field"),
        (lambda h: h["tensors"][0].update(name="bad name!"), "header_field"),
        (lambda h: h["tensors"][0].update(scale=2.0), "header_field"),
        (lambda h: h["tensors"][0].update(clip=[2.0, 1.0]), "header_field"),
        (lambda h: h.update(tensors=[]), "header_field"),
        (lambda h: h.pop("filter"), "header_field"),
        (lambda h: h.update(filter="bitshuffle"), "header_field"),
        (lambda h: h.update(filter=None), "header_field"),
        (lambda h: h.update(filter=1), "header_field"),
        (lambda h: h.update(filter=b"shuffle"), "header_field"),
        (lambda h: h.update(filter="shuffle", chunk=(64 << 10) + 2), "header_field"),
    ],
)
def test_crafted_headers_are_refused_with_a_reason(mutate, reason):
    header, payload = _valid_header_and_payload()
    mutate(header)
    assert _reasons(_frame(header, payload), FrameDecoder()) == reason


def test_errors_quote_a_crafted_header_bounded():
    header, payload = _valid_header_and_payload()
    header["precision"] = "fp" + "9" * 30_000
    with pytest.raises(FrameDecodeError) as info:
        FrameDecoder().decode(_frame(header, payload))
    assert info.value.reason == "header_field" and "precision must be one of" in str(info.value)
    assert len(str(info.value)) < 400 and "characters)" in str(info.value)


def test_prefix_checks():
    header, payload = _valid_header_and_payload()
    good = _frame(header, payload)
    dec = FrameDecoder()
    assert _reasons(good[:20], dec) == "truncated"
    assert _reasons(b"XXXX" + good[4:], dec) == "bad_magic"
    assert _reasons(good[:4] + b"\x01" + good[5:], dec) == "bad_version"  # no filter field
    assert _reasons(good[:4] + b"\x03" + good[5:], dec) == "bad_version"
    assert _reasons(good[:5] + b"\x07" + good[6:], dec) == "bad_integrity_kind"
    assert _reasons(good[:6] + b"\x00\x01" + good[8:], dec) == "reserved_nonzero"
    assert _reasons(good + b"\x00", dec) == "length_mismatch"
    assert _reasons(_frame(header, payload, hlen_delta=1), dec) == "length_mismatch"
    small = FrameDecoder(FrameLimits(max_header_bytes=64))
    assert _reasons(good, small) == "header_too_large"
    assert _reasons(good, FrameDecoder(FrameLimits(max_payload_bytes=100))) == "payload_too_large"


def test_allowed_shapes():
    feats = _feats(split=3)
    data = _encode(feats, "fp16", "lz4").data
    shapes = {(3, n): tuple(t.shape) for n, t in feats.tensors.items()}
    assert FrameDecoder(FrameLimits(allowed_shapes=shapes)).decode(data).header.split == 3
    wrong = dict(shapes)
    wrong[(3, "x")] = (6, 16, 20, 25)
    assert _reasons(data, FrameDecoder(FrameLimits(allowed_shapes=wrong))) == "shape"
    other_split = {(4, n): s for (_, n), s in shapes.items()}
    assert _reasons(data, FrameDecoder(FrameLimits(allowed_shapes=other_split))) == "shape"


def test_encoder_limits():
    feats = _feats()
    with pytest.raises(FrameEncodeError, match="meta is"), FrameEncoder() as enc:
        enc.encode(
            feats, vehicle_id=1, seq=1, capture_time=0, send_time=0, meta={"b": b"x" * 20000}
        )
    tiny = CodecConfig(limits=FrameLimits(max_raw_bytes=1000))
    with pytest.raises(FrameEncodeError, match="exceeds the limits"), FrameEncoder(tiny) as enc:
        enc.encode(feats, vehicle_id=1, seq=1, capture_time=0, send_time=0, meta={})
    with pytest.raises(FrameEncodeError, match="tensor name"), FrameEncoder() as enc:
        enc.encode(
            Feats(1, "fp32", {"a b": torch.ones(2)}),
            vehicle_id=1, seq=1, capture_time=0, send_time=0, meta={},
        )  # fmt: skip


@pytest.mark.parametrize("codec", ["zlib", "zstd", "lz4"])
def test_decompression_bomb_is_bounded(codec):
    """A chunk that inflates past its declared size fails without allocating the inflated size."""
    bomb_raw = bytes(64 << 20)  # 64 MiB of zeros compresses to a few kB
    cfg = CompressionConfig(codec=codec, chunk_bytes=64 << 20)
    from common.codec.compression import Compressor

    (bomb,) = Compressor(cfg).compress(memoryview(bomb_raw))
    del bomb_raw
    header, _ = _valid_header_and_payload(codec)
    # One tensor of 4096 float32s (16 KiB declared) whose single chunk is the bomb.
    header["tensors"] = [header["tensors"][0]]
    header["tensors"][0].update(shape=[4096], length=len(bomb), chunks=[len(bomb)], offset=0)
    data = _frame(header, bomb)
    tracemalloc.start()
    try:
        assert _reasons(data, FrameDecoder()) == "decompress"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, peak


def test_decompress_chunk_exact_size():
    raw = b"abc" * 1000
    for codec in ("zlib", "zstd", "lz4"):
        from common.codec.compression import Compressor

        (c,) = Compressor(CompressionConfig(codec=codec)).compress(memoryview(raw))
        assert decompress_chunk(codec, c, len(raw)) == raw
        with pytest.raises(CompressionError):
            decompress_chunk(codec, c, len(raw) - 1)
        with pytest.raises(CompressionError):
            decompress_chunk(codec, c, len(raw) + 1)
        with pytest.raises(CompressionError):
            decompress_chunk(codec, c[: len(c) // 2], len(raw))


def test_bad_compression_configs():
    with pytest.raises(CompressionError, match="unknown codec"):
        CompressionConfig(codec="brotli")
    with pytest.raises(CompressionError, match="level"):
        CompressionConfig(codec="zlib", level=12)
    with pytest.raises(CompressionError, match="chunk_bytes"):
        CompressionConfig(chunk_bytes=10)


# --- real activations from the model (random weights) --------------------------------------------


@pytest.fixture(scope="module")
def model_and_inputs():
    from common.perception.model import build_model

    model = build_model("test")
    return model, model.example_inputs(seed=0)


@pytest.mark.parametrize("precision", ["fp32", "fp16", "fp8"])
@pytest.mark.parametrize("split", [1, 8, 14])  # 8 and 14 also carry c3 (and c4)
def test_round_trip_real_activations(model_and_inputs, precision, split):
    from common.perception.model import FrameMeta

    model, inputs = model_and_inputs
    feats = model.run_local(inputs, split=split, precision=precision)
    assert list(feats.tensors) == list(model.split_layout(split))
    meta = inputs.meta.to_wire()
    for codec, filt in [(c, f) for c in CODECS for f in FILTERS]:
        cfg = CodecConfig(compression=CompressionConfig(codec=codec, filter=filt))
        with FrameEncoder(cfg) as enc:
            frame = enc.encode(
                feats, vehicle_id=1, seq=5, capture_time=1.0, send_time=1.01, meta=meta
            )
        dec = FrameDecoder().decode(frame.data)
        assert (dec.header.codec, dec.header.filter) == (codec, filt)
        assert FrameMeta.from_wire(dec.header.meta).to_wire() == meta
        back = split_features(dec)
        assert back.split == split and back.precision == precision
        assert list(back.tensors) == list(feats.tensors)
        for entry in dec.header.tensors:
            src = feats.tensors[entry.name].float() * feats.scales.get(entry.name, 1.0)
            ref = src.clamp(*entry.clip)
            got = back.tensors[entry.name]
            assert _max_error_ok(got, ref, precision, entry.scale), (codec, filt, entry.name)
        # The cloud half accepts the decoded features.
        if codec == "zlib" and filt == "none":
            dets = model.run_cloud(back, inputs.meta, split)
            assert dets is not None


# --- fuzzing --------------------------------------------------------------------------------------

_SMALL = FrameLimits(max_header_bytes=4096, max_meta_bytes=1024, max_payload_bytes=1 << 16,
                     max_raw_bytes=1 << 16)  # fmt: skip


def _decode_only_our_error(data: bytes, decoder: FrameDecoder) -> None:
    tracemalloc.start()
    try:
        with contextlib.suppress(FrameDecodeError):
            decoder.decode(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Nothing beyond the limits: decompressed bytes <= 64 KiB, plus parsing overhead.
    assert peak < (1 << 16) + 16 * len(data) + (512 << 10), peak


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2048))
def test_fuzz_arbitrary_bytes(data):
    _decode_only_our_error(data, FrameDecoder(_SMALL))
    _decode_only_our_error(MAGIC + bytes([VERSION, 0, 0, 0]) + data, FrameDecoder(_SMALL))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=1024), st.binary(max_size=512))
def test_fuzz_arbitrary_header_bytes_with_valid_crc(header_bytes, payload):
    body = struct.pack(">4sBBHIIQ", MAGIC, VERSION, 0, 0, 7, len(header_bytes), len(payload))
    body += header_bytes + payload
    _decode_only_our_error(body + struct.pack(">I", zlib.crc32(body)), FrameDecoder(_SMALL))


_msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5)
    | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30,
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(
    ["vehicle", "seq", "capture_t", "send_t", "split", "precision", "codec", "level", "filter",
     "chunk", "clip_pct", "tensors", "meta"])),
    _msgpack_values | st.sampled_from(FILTERS)))  # fmt: skip
def test_fuzz_header_parser_structured(h):
    with contextlib.suppress(FrameDecodeError):
        parse_header(msgpack.packb(h, use_bin_type=True), _SMALL)


_SEED_FRAME = _encode(
    Feats(1, "fp32", {"x": torch.randn(4, 300, generator=torch.Generator().manual_seed(3))}),
    "fp16",
    "zlib",
).data


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_mutated_valid_frames(data):
    frame = bytearray(_SEED_FRAME[:-4])
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(frame) - 1))
        frame[pos] = data.draw(st.integers(0, 255))
    frame += struct.pack(">I", zlib.crc32(frame))
    _decode_only_our_error(bytes(frame), FrameDecoder(_SMALL))


def test_fuzz_deep_nesting_is_refused():
    deep = b"\x91" * 5000 + b"\xc0"  # 5000 nested one-element arrays
    with pytest.raises(FrameDecodeError):
        parse_header(deep, FrameLimits())
    with pytest.raises(FrameDecodeError):
        parse_header(msgpack.packb(msgpack.ExtType(5, b"xx")), FrameLimits())


def test_numpy_inputs_are_accepted():
    feats = Feats(1, "fp32", {"x": np.arange(24, dtype=np.float32).reshape(2, 3, 4)})
    got = FrameDecoder().decode(_encode(feats, "fp32", "none", clip=False).data).tensors["x"]
    assert got.tolist() == np.arange(24, dtype=np.float32).reshape(2, 3, 4).tolist()


@pytest.mark.parametrize(
    ("precision", "poison"),
    [("fp32", struct.pack("<f", float("nan"))), ("fp16", b"\x00\x7c"), ("fp8", b"\x7f")],
)
def test_decoder_refuses_non_finite_payloads(precision, poison):
    """A sender that puts NaN/inf on the wire (valid CRC) is refused with ``non_finite``."""
    header, payload = _valid_header_and_payload("none", precision)
    payload = poison + payload[len(poison) :]
    assert _reasons(_frame(header, payload), FrameDecoder()) == "non_finite"
    assert FrameDecoder(check_finite=False).decode(_frame(header, payload)).header.seq == 42


def test_fp8_scale_is_bounded():
    header, payload = _valid_header_and_payload("none", "fp8")
    header["tensors"][0]["scale"] = 1e37  # 448 * 1e37 overflows float32
    assert _reasons(_frame(header, payload), FrameDecoder()) == "header_field"


# --- the byte-shuffle filter and the fast paths ---------------------------------------------------


def test_default_config_is_clip_and_zstd_level_1():
    cfg = CodecConfig()
    assert cfg.clip == ClipConfig() and (cfg.clip.low, cfg.clip.high) == (10.0, 90.0)
    comp = cfg.compression
    assert (comp.codec, comp.level, comp.filter, comp.label) == ("zstd", None, "none", "zstd-1")
    assert CompressionConfig("zlib", filter="shuffle").label == "zlib-6+shuffle"
    assert CompressionConfig("lz4").label == "lz4"
    enc = _encode(_feats(), "fp16", "zstd")
    assert (enc.header.codec, enc.header.filter) == ("zstd", "none")
    # Level None means the codec's default: zstd 1 here, zlib 6 (the paper-like setting).
    assert Compressor(CompressionConfig("zstd")).compress(memoryview(b"ab" * 5000)) == Compressor(
        CompressionConfig("zstd", 1)
    ).compress(memoryview(b"ab" * 5000))
    raw = np.random.default_rng(0).integers(0, 4, 20000, dtype=np.uint8).tobytes()
    assert Compressor(CompressionConfig("zlib")).compress(memoryview(raw)) == [
        zlib.compress(raw, 6)
    ]


@pytest.mark.parametrize("itemsize", [1, 2, 4])
def test_shuffle_groups_bytes_by_significance_and_inverts(itemsize):
    raw = np.random.default_rng(itemsize).integers(0, 256, 4096 * itemsize, np.uint8).tobytes()
    sh = bytes(shuffle_bytes(memoryview(raw), itemsize))
    n = len(raw) // itemsize
    for b in range(itemsize):  # plane b holds byte b of every element, in element order
        assert sh[b * n : (b + 1) * n] == raw[b::itemsize]
    back = np.zeros(len(raw), np.uint8)
    unshuffle_into(back, sh, itemsize)
    assert back.tobytes() == raw
    with pytest.raises(CompressionError):
        unshuffle_into(np.zeros(len(raw) - 1, np.uint8), sh, itemsize)
    if itemsize > 1:
        with pytest.raises(CompressionError, match="whole"):
            shuffle_bytes(memoryview(raw[:-1]), itemsize)


def test_shuffle_changes_the_payload_only_for_multibyte_dtypes():
    feats = _feats()
    for precision in ("fp32", "fp16", "fp8"):
        plain = _encode(feats, precision, "none", filter="none")
        sh = _encode(feats, precision, "none", filter="shuffle")
        p_plain = plain.data[-4 - plain.header.payload_bytes : -4]
        p_sh = sh.data[-4 - sh.header.payload_bytes : -4]
        assert (p_plain == p_sh) == (precision == "fp8"), precision
        got = FrameDecoder().decode(sh.data).tensors
        ref = FrameDecoder().decode(plain.data).tensors
        assert all(torch.equal(got[k], ref[k]) for k in ref)


def test_shuffled_multithreaded_compression_is_byte_identical():
    x = torch.randn(1, 600_000).clamp(-1, 1)
    feats = Feats(1, "fp16", {"x": x})
    kw = {"chunk_bytes": 64 << 10, "parallel_min_bytes": 1 << 20, "filter": "shuffle"}
    one = _encode(feats, "fp16", "zstd", clip=False, threads=1, **kw)
    four = _encode(feats, "fp16", "zstd", clip=False, threads=4, **kw)
    assert one.data == four.data
    one_dec = FrameDecoder().decode(one.data).tensors["x"]
    assert torch.equal(FrameDecoder(threads=3).decode(four.data).tensors["x"], one_dec)
    assert torch.equal(one_dec, x.half().float())


def test_bad_filter_configs():
    with pytest.raises(CompressionError, match="unknown filter"):
        CompressionConfig(filter="bitshuffle")
    with pytest.raises(CompressionError, match="divisible by 4"):
        CompressionConfig(filter="shuffle", chunk_bytes=(64 << 10) + 2)
    with pytest.raises(CompressionError, match="unknown filter"):
        Compressor(CompressionConfig()).decompress_into(bytearray(4), "none", [b"abcd"], [4],
                                                        filter="xor")  # fmt: skip


def test_filter_mismatch_between_header_and_chunks_is_not_a_crash():
    """A frame that claims ``shuffle`` for unshuffled chunks decodes to other values or is refused."""
    header, payload = _valid_header_and_payload("zstd", "fp32")
    header["filter"] = "shuffle"
    with contextlib.suppress(FrameDecodeError):
        FrameDecoder().decode(_frame(header, payload))


@settings(max_examples=200, deadline=None)
@given(
    filt=_msgpack_values | st.sampled_from((*FILTERS, "Shuffle", "none\x00", "")),
    chunk=st.one_of(st.just(None), st.integers(-10, 1 << 27)),
    precision=st.sampled_from(["fp32", "fp16", "fp8"]),
)
def test_fuzz_filter_and_chunk_fields(filt, chunk, precision):
    """Arbitrary values of the new ``filter`` field (and ``chunk``) in an otherwise valid frame."""
    header, payload = _HEADERS[precision]
    header = msgpack.unpackb(msgpack.packb(header))  # a fresh copy
    header["filter"] = filt
    if chunk is not None:
        header["chunk"] = chunk
    try:
        dec = FrameDecoder().decode(_frame(header, payload))
    except FrameDecodeError as exc:
        if filt not in FILTERS:
            assert exc.reason == "header_field"
        return
    assert dec.header.filter == filt and filt in FILTERS


_HEADERS = {p: _valid_header_and_payload("zlib", p) for p in ("fp32", "fp16", "fp8")}


def test_fp8_table_conversion_matches_torch():
    bits = torch.arange(256, dtype=torch.uint8)
    for scale in (1.0, 0.0123, 3.5):
        ref = bits.view(torch.float8_e4m3fn).float() * scale
        got = torch.from_numpy(fp8_to_float32(bits.numpy(), scale))
        assert torch.equal(torch.isnan(got), torch.isnan(ref))
        fin = ~torch.isnan(ref)
        assert torch.equal(got[fin], ref[fin])


def test_fp16_value_range_skips_only_a_no_op_saturation():
    x = np.random.default_rng(0).standard_normal(10000).astype(np.float32) * 100
    lo, hi = float(x.min()), float(x.max())
    a = quantize(x, "fp16", value_range=(lo, hi)).data
    b = quantize(x, "fp16").data
    assert np.array_equal(a, b) and np.array_equal(b, x.astype(np.float16))
    big = np.array([1e6, -1e6, 3.0], np.float32)  # a range beyond fp16 still saturates
    got = quantize(big, "fp16", value_range=(-1e6, 1e6)).data.tolist()
    assert got == [FP16_MAX, -FP16_MAX, 3.0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_is_refused_when_percentiles_are_sampled(bad):
    """Above 256 Ki elements the percentiles come from a sample; one bad element is still found."""
    x = torch.randn(1, (1 << 18) + 1000, generator=torch.Generator().manual_seed(0))
    x[0, 12345] = bad
    assert ClipConfig().exact_max_elements < x.numel()
    with pytest.raises(FrameEncodeError, match="NaN or infinite"):
        _encode(Feats(1, "fp32", {"x": x}), "fp16", "zstd", clip=True)
