"""The feature frame: what the vehicle sends the cloud for one camera cycle (sans-IO).

Encoding is the paper's Algorithm 2 after the backbone: every tensor is turned into float32
(fp8 inputs are dequantized with their scale first), checked finite (its min and max), percentile-
clipped (:mod:`common.codec.clipping`), quantized to the frame's precision (:mod:`common.codec.quantization`),
optionally byte-shuffled, and compressed losslessly in chunks (:mod:`common.codec.compression`). The
default :class:`CodecConfig` is clip 10/90 (sampled percentiles above 256 Ki elements) + zstandard
level 1, no filter; the paper's setting is ``CodecConfig(compression=CompressionConfig("zlib"))``. Decoding checks everything before it allocates and returns float32
tensors (Algorithm 3, lines 1-2).

Frame layout (all integers big-endian)::

    offset  size  field
    0       4     magic  b"BSFR"
    4       1     format version (2; version 1 had no ``filter`` field and is refused)
    5       1     integrity kind: 0 = CRC32 (4-byte tag), 1 = HMAC-SHA256 (32-byte tag)
    6       2     reserved, must be 0
    8       4     vehicle id (uint32; repeated in the header, must match)
    12      4     header length H in bytes (uint32)
    16      8     payload length P in bytes (uint64)
    24      H     header: a msgpack map (below)
    24+H    P     payload: the compressed chunks of every tensor, tensor after tensor
    24+H+P  4|32  tag: CRC32, or HMAC-SHA256 with the vehicle's pre-shared key, over bytes 0..24+H+P

Header fields (msgpack map, string keys; every one required, nothing else allowed):

=============  ===========================================================================
``vehicle``    uint32, the sending vehicle (equal to the prefix's)
``seq``        uint64, the frame sequence number of that vehicle
``capture_t``  float, capture time of the camera images, seconds on the sender's clock
``send_t``     float, time the frame was encoded for sending, same clock
``split``      int 0..255, backbone blocks run on the vehicle (the split index)
``precision``  ``"fp32"`` | ``"fp16"`` | ``"fp8"``
``codec``      ``"none"`` | ``"zlib"`` | ``"zstd"`` | ``"lz4"``
``level``      int or nil, the codec level used (informational)
``filter``     ``"none"`` | ``"shuffle"``: the byte filter applied to every chunk before the
               codec (``shuffle``: bytes grouped by significance over the wire dtype's elements;
               the identity for fp8; ``chunk`` must then be a multiple of the dtype's size)
``chunk``      int, raw bytes per compression chunk (4 KiB .. 64 MiB, a multiple of 4, so that
               chunks hold whole elements; no chunk may exceed a quarter of ``max_raw_bytes``)
``clip_pct``   nil (no clipping) or [low, high] percentiles
``tensors``    list of maps, in the model's order: ``name`` (str, ``[A-Za-z0-9_.:/-]``, at most
               64 chars), ``dtype`` (the precision's wire dtype), ``shape`` (list of ints >= 1),
               ``scale`` (float > 0; real value = stored value * scale; 1 unless fp8),
               ``clip`` (nil or [low, high] thresholds applied), ``offset`` and ``length`` (its
               byte range in the payload; tensors are contiguous and cover the payload),
               ``chunks`` (list of the compressed size of every chunk, each at least what
               its codec needs for its raw size: never 0)
``meta``       bin: the msgpack encoding of the frame metadata (``FrameMeta.to_wire()``: camera
               calibration, ego pose, scene, timestamp), at most ``max_meta_bytes``; the codec
               treats it as opaque, the cloud validates it with ``FrameMeta.from_wire``
=============  ===========================================================================

Limits (:class:`FrameLimits`, defaults): header 64 KiB, meta 16 KiB, payload 1 GiB, decoded
total 1 GiB (the tensors as float32, whatever the wire precision), 16 tensors, 6 dimensions,
msgpack nesting 8 levels; optionally the exact shape of every (split, tensor name).

Decoding order: prefix (magic, version, kind, reserved, lengths against the limits and the
buffer), then the tag (so no unauthenticated byte reaches msgpack when a key is set), then the
header (bounded msgpack: lengths and depth; schema; layout: byte ranges, chunk counts and sizes
against the shapes, the codec's smallest chunk and the bytes present, the decoded total), then
every chunk's framing (zlib header, zstd content size), and only then the output is allocated:
each chunk is decompressed straight into it (fp32) or into a scratch buffer of the chunk's size
(never more; trailing bytes refused) that is unshuffled and converted into it; non-finite results
are refused. Peak memory is the output plus about one chunk: at most about twice
``max_raw_bytes`` (``bevsplit bench decoder``). Any failure, for any input, raises
:class:`FrameDecodeError` with a short ``reason`` code (for drop counters) and a message that
quotes network data only bounded (:func:`common.quote.quote`).

Non-finite features (NaN, +-inf) are refused by the encoder (:class:`FrameEncodeError`).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
import struct
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import msgpack
import numpy as np

from common.adaptation.keys import PRECISIONS, Precision
from common.codec.clipping import ClipConfig, ClipError, clip, clip_thresholds
from common.codec.compression import (
    CHUNK_ALIGN,
    CODECS,
    FILTERS,
    MAX_CHUNK_BYTES,
    MIN_CHUNK_BYTES,
    CompressionConfig,
    CompressionError,
    Compressor,
    check_chunk,
    chunk_sizes,
    decompress_chunk_into,
    min_compressed_bytes,
    unshuffle_into,
)
from common.codec.quantization import (
    ITEMSIZE,
    WIRE_DTYPES,
    QuantizationError,
    choose_scale,
    dequantize_into,
    fp8_table,
    fp8_to_float32,
    quantize,
)
from common.codec.tag_memo import TagMemo
from common.quote import quote

MAGIC = b"BSFR"
VERSION = 2
KIND_CRC32 = 0
KIND_HMAC_SHA256 = 1
TAG_BYTES = {KIND_CRC32: 4, KIND_HMAC_SHA256: 32}
_PREFIX = struct.Struct(">4sBBHIIQ")
_MAX_FP8_SCALE = float(np.finfo(np.float32).max) / 448.0
PREFIX_BYTES = _PREFIX.size  # 24
_NAME_RE = re.compile(r"^[A-Za-z0-9_.:/\-]{1,64}$")
_HEADER_KEYS = frozenset(
    {
        "vehicle",
        "seq",
        "capture_t",
        "send_t",
        "split",
        "precision",
        "codec",
        "level",
        "filter",
        "chunk",
        "clip_pct",
        "tensors",
        "meta",
    }
)
_TENSOR_KEYS = frozenset({"name", "dtype", "shape", "scale", "clip", "offset", "length", "chunks"})


def peek_vehicle_id(data: bytes | bytearray | memoryview) -> int | None:
    """The vehicle id in a frame's prefix (unverified), or None if the bytes are too short."""
    if len(data) < PREFIX_BYTES:
        return None
    return int(_PREFIX.unpack_from(data, 0)[4])


class FrameDecodeError(ValueError):
    """A frame was refused. ``reason`` is a short code for drop counters; the message says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class FrameEncodeError(ValueError):
    """The features or arguments cannot be encoded into a frame (names what was wrong)."""


@dataclass(frozen=True)
class FrameLimits:
    """Bounds on what a frame may declare; both sides use them (the encoder refuses to exceed).

    ``max_raw_bytes`` bounds what decoding a frame yields: its tensors as float32, 4 bytes per
    element whatever the wire precision (at fp32 that is the decompressed size; an fp8 frame
    decompresses to a quarter of it). A decode's peak memory stays below about twice this bound
    for every precision and codec; ``bevsplit bench decoder`` measures it. No chunk may
    decompress to more than :attr:`max_chunk_raw_bytes`. ``max_depth`` bounds the nesting of the
    msgpack header and meta.
    """

    max_header_bytes: int = 64 << 10
    max_meta_bytes: int = 16 << 10
    max_payload_bytes: int = 1 << 30
    max_raw_bytes: int = 1 << 30
    max_tensors: int = 16
    max_ndim: int = 6
    max_split: int = 255
    max_depth: int = 8
    # (split, tensor name) -> shape; when set, a frame's tensors must be exactly these.
    allowed_shapes: Mapping[tuple[int, str], tuple[int, ...]] | None = None

    @property
    def max_chunk_raw_bytes(self) -> int:
        """The most raw bytes one chunk may hold: a quarter of ``max_raw_bytes`` (at least
        4 KiB), so that a chunk's temporaries (two copies of it with lz4) stay within half of
        the bound while the output fills the other half."""
        return max(MIN_CHUNK_BYTES, self.max_raw_bytes // 4)


class FeaturesLike(Protocol):
    """What the encoder needs of ``common.perception.model.SplitFeatures``."""

    split: int
    precision: str
    tensors: Mapping[str, Any]
    scales: Mapping[str, float]


@dataclass(frozen=True)
class TensorEntry:
    name: str
    dtype: str
    shape: tuple[int, ...]
    scale: float
    clip: tuple[float, float] | None
    offset: int
    length: int
    chunks: tuple[int, ...]

    @property
    def elements(self) -> int:
        return math.prod(self.shape)

    @property
    def raw_length(self) -> int:
        """Decompressed bytes on the wire (the wire dtype's size per element)."""
        return self.elements * ITEMSIZE[self.dtype]

    @property
    def decoded_length(self) -> int:
        """Bytes of the decoded float32 tensor."""
        return self.elements * 4


@dataclass(frozen=True)
class FrameHeader:
    vehicle_id: int
    seq: int
    capture_time: float
    send_time: float
    split: int
    precision: Precision
    codec: str
    level: int | None
    filter: str
    chunk_bytes: int
    clip_percentiles: tuple[float, float] | None
    tensors: tuple[TensorEntry, ...]
    meta: dict[str, Any]

    @property
    def raw_bytes(self) -> int:
        return sum(t.raw_length for t in self.tensors)

    @property
    def decoded_bytes(self) -> int:
        """What decoding yields: the float32 bytes of every tensor (at most ``max_raw_bytes``)."""
        return sum(t.decoded_length for t in self.tensors)

    @property
    def payload_bytes(self) -> int:
        return sum(t.length for t in self.tensors)


@dataclass(frozen=True)
class EncodeTimings:
    """Seconds spent in each step of one encode (``time.perf_counter``)."""

    prepare_s: float = 0.0
    clip_s: float = 0.0
    quantize_s: float = 0.0
    compress_s: float = 0.0
    pack_s: float = 0.0
    total_s: float = 0.0


@dataclass(frozen=True)
class EncodedFrame:
    data: bytes
    header: FrameHeader
    float32_bytes: int  # the features' size as float32, before quantization
    raw_bytes: int  # the quantized size, before compression
    timings: EncodeTimings


@dataclass(frozen=True)
class EncodedTensors:
    """A frame's payload: its tensors clipped, quantized and compressed, with their table
    (:meth:`FrameEncoder.encode_tensors`); :meth:`FrameEncoder.seal` frames it."""

    split: int
    precision: str
    entries: tuple[dict[str, Any], ...]  # the header's tensor table
    chunks: tuple[bytes, ...]  # the payload, chunk by chunk
    payload_bytes: int
    float32_bytes: int
    raw_bytes: int
    timings: EncodeTimings  # prepare, clip, quantize and compress of the tensors' encode


@dataclass(frozen=True)
class DecodedFrame:
    """A verified, decoded frame. The model's view of it (``SplitFeatures``) is made in the
    perception layer: :func:`common.perception.pipeline.split_features`."""

    header: FrameHeader
    tensors: dict[str, Any]  # name -> float32 torch tensor, in the frame's order


# --------------------------------------------------------------------------------------------------
# Encoding


@dataclass(frozen=True)
class CodecConfig:
    """Vehicle-side settings: clipping (``None`` turns it off) and compression.

    Defaults: clip 10/90 (:class:`ClipConfig`), zstandard level 1 without a filter
    (:class:`CompressionConfig`): the setting that keeps encode below ``nano``'s split-1 local
    compute (``bevsplit bench fragments``). Paper-like: ``compression=CompressionConfig("zlib")``.
    """

    clip: ClipConfig | None = field(default_factory=ClipConfig)
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    limits: FrameLimits = field(default_factory=FrameLimits)


def _as_float32(name: str, tensor: Any, scale: float) -> np.ndarray:
    import torch  # lazy: the codec loads without torch (the cloud's protocol peeks at frames)

    t = torch.as_tensor(tensor).detach().cpu()
    if not t.is_floating_point():
        raise FrameEncodeError(f"tensor {name!r} has dtype {t.dtype}; expected a float dtype")
    if t.dtype == torch.float8_e4m3fn:
        return fp8_to_float32(t.contiguous().view(torch.uint8).numpy(), float(scale))
    if t.dtype != torch.float32:
        t = t.float()  # a new tensor: scaling it in place touches nothing of the caller's
        if scale != 1.0:
            t.mul_(float(scale))
    elif scale != 1.0:
        t = t * float(scale)
    return t.contiguous().numpy()


class FrameEncoder:
    """Turns split features into frame bytes. Holds a compressor (and its thread pool)."""

    def __init__(self, config: CodecConfig | None = None, *, hmac_key: bytes | None = None) -> None:
        self.config = config or CodecConfig()
        if hmac_key is not None and len(hmac_key) < 16:
            raise FrameEncodeError("an HMAC key must be at least 16 bytes")
        self.hmac_key = hmac_key
        self._compressor = Compressor(self.config.compression)

    def close(self) -> None:
        self._compressor.close()

    def __enter__(self) -> FrameEncoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def encode(
        self,
        features: FeaturesLike,
        *,
        vehicle_id: int,
        seq: int,
        capture_time: float,
        send_time: float,
        meta: Mapping[str, Any],
        precision: str | None = None,
    ) -> EncodedFrame:
        """One frame: :meth:`encode_tensors` then :meth:`seal`."""
        t_start = time.perf_counter()
        precision = precision or features.precision
        if precision not in PRECISIONS:
            raise FrameEncodeError(f"unknown precision {precision!r}")
        _check_frame_fields(vehicle_id, seq, capture_time, send_time)
        tensors = self.encode_tensors(features, precision=precision)
        return self._seal(tensors, vehicle_id, seq, capture_time, send_time, meta, t_start)

    def encode_tensors(
        self, features: FeaturesLike, *, precision: str | None = None
    ) -> EncodedTensors:
        """Clip, quantize and compress the features: the payload of a frame, not yet framed."""
        cfg = self.config
        limits = cfg.limits
        precision = precision or features.precision
        if precision not in PRECISIONS:
            raise FrameEncodeError(f"unknown precision {precision!r}")
        if not (0 <= features.split <= limits.max_split):
            raise FrameEncodeError(f"split {features.split} outside 0..{limits.max_split}")
        if not 1 <= len(features.tensors) <= limits.max_tensors:
            raise FrameEncodeError(
                f"{len(features.tensors)} tensors; a frame holds 1..{limits.max_tensors}"
            )
        wire_dtype = WIRE_DTYPES[precision]
        entries: list[dict[str, Any]] = []
        chunks_all: list[bytes] = []
        offset = 0
        float32_bytes = 0
        raw_bytes = 0
        tensor_raw_lengths: list[int] = []
        t_prep = t_clip = t_quant = t_comp = 0.0
        for name, tensor in features.tensors.items():
            if not _NAME_RE.match(name):
                raise FrameEncodeError(f"tensor name {name!r} must match {_NAME_RE.pattern}")
            t0 = time.perf_counter()
            x = _as_float32(name, tensor, float(features.scales.get(name, 1.0)))
            if x.ndim == 0 or x.ndim > limits.max_ndim or 0 in x.shape:
                raise FrameEncodeError(
                    f"tensor {name!r} has shape {x.shape}; need 1..{limits.max_ndim} dims >= 1"
                )
            t1 = time.perf_counter()
            t_prep += t1 - t0
            # min and max propagate NaN and show +-inf: both finite <=> every element finite.
            lo, hi = float(x.min()), float(x.max())
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise FrameEncodeError(f"tensor {name!r} holds NaN or infinite values")
            clip_pair: tuple[float, float] | None = None
            if cfg.clip is not None:
                try:
                    th = clip_thresholds(x, cfg.clip)
                except ClipError as exc:
                    raise FrameEncodeError(f"tensor {name!r}: {exc}") from None
                if th.low > lo or th.high < hi:  # otherwise clipping changes nothing
                    x = clip(x, th)
                lo, hi = th.low, th.high
                clip_pair = (lo, hi)
            t2 = time.perf_counter()
            t_clip += t2 - t1
            try:
                q = quantize(x, precision, choose_scale(precision, lo, hi), value_range=(lo, hi))
            except QuantizationError as exc:
                raise FrameEncodeError(f"tensor {name!r}: {exc}") from None
            t3 = time.perf_counter()
            t_quant += t3 - t2
            chunks = self._compressor.compress(q.tobytes_view(), q.data.itemsize)
            t_comp += time.perf_counter() - t3
            length = sum(len(c) for c in chunks)
            entries.append(
                {
                    "name": name,
                    "dtype": wire_dtype,
                    "shape": list(x.shape),
                    "scale": float(q.scale),
                    "clip": list(clip_pair) if clip_pair is not None else None,
                    "offset": offset,
                    "length": length,
                    "chunks": [len(c) for c in chunks],
                }
            )
            chunks_all.extend(chunks)
            offset += length
            float32_bytes += x.size * 4
            raw_bytes += q.data.nbytes
            tensor_raw_lengths.append(q.data.nbytes)
        if float32_bytes > limits.max_raw_bytes or offset > limits.max_payload_bytes:
            raise FrameEncodeError(
                f"frame of {float32_bytes} decoded (float32) / {offset} payload bytes exceeds "
                f"the limits ({limits.max_raw_bytes} / {limits.max_payload_bytes})"
            )
        comp = cfg.compression
        largest_chunk = max(min(q_len, comp.chunk_bytes) for q_len in tensor_raw_lengths)
        if largest_chunk > limits.max_chunk_raw_bytes:
            raise FrameEncodeError(
                f"chunks of {largest_chunk} raw bytes exceed the limit of "
                f"{limits.max_chunk_raw_bytes} (a quarter of max_raw_bytes): lower chunk_bytes"
            )
        return EncodedTensors(
            split=int(features.split),
            precision=precision,
            entries=tuple(entries),
            chunks=tuple(chunks_all),
            payload_bytes=offset,
            float32_bytes=float32_bytes,
            raw_bytes=raw_bytes,
            timings=EncodeTimings(
                prepare_s=t_prep, clip_s=t_clip, quantize_s=t_quant, compress_s=t_comp
            ),
        )

    def seal(
        self,
        tensors: EncodedTensors,
        *,
        vehicle_id: int,
        seq: int,
        capture_time: float,
        send_time: float,
        meta: Mapping[str, Any],
    ) -> EncodedFrame:
        """Frame ``tensors`` (from :meth:`encode_tensors` of this encoder's configuration): the
        header of this vehicle, seq and times, and the tag (HMAC or CRC) over the whole frame. One
        set of tensors can be sealed into many frames, each a complete frame of its own."""
        t_start = time.perf_counter()
        _check_frame_fields(vehicle_id, seq, capture_time, send_time)
        return self._seal(tensors, vehicle_id, seq, capture_time, send_time, meta, t_start)

    def _seal(
        self,
        tensors: EncodedTensors,
        vehicle_id: int,
        seq: int,
        capture_time: float,
        send_time: float,
        meta: Mapping[str, Any],
        t_start: float,
    ) -> EncodedFrame:
        t4 = time.perf_counter()
        cfg = self.config
        limits = cfg.limits
        try:
            meta_bin = msgpack.packb(dict(meta), use_bin_type=True)
        except (TypeError, ValueError) as exc:
            raise FrameEncodeError(f"meta is not msgpack-serialisable: {exc}") from None
        if len(meta_bin) > limits.max_meta_bytes:
            raise FrameEncodeError(
                f"meta is {len(meta_bin)} bytes packed; the limit is {limits.max_meta_bytes}"
            )
        comp = cfg.compression
        offset = tensors.payload_bytes
        header_map = {
            "vehicle": vehicle_id,
            "seq": seq,
            "capture_t": float(capture_time),
            "send_t": float(send_time),
            "split": tensors.split,
            "precision": tensors.precision,
            "codec": comp.codec,
            "level": comp.level,
            "filter": comp.filter,
            "chunk": comp.chunk_bytes,
            "clip_pct": [cfg.clip.low, cfg.clip.high] if cfg.clip is not None else None,
            "tensors": list(tensors.entries),
            "meta": meta_bin,
        }
        header_bin = msgpack.packb(header_map, use_bin_type=True)
        if len(header_bin) > limits.max_header_bytes:
            raise FrameEncodeError(
                f"header is {len(header_bin)} bytes; the limit is {limits.max_header_bytes} "
                "(fewer chunks: raise chunk_bytes)"
            )
        kind = KIND_HMAC_SHA256 if self.hmac_key is not None else KIND_CRC32
        prefix = _PREFIX.pack(MAGIC, VERSION, kind, 0, vehicle_id, len(header_bin), offset)
        parts = [prefix, header_bin, *tensors.chunks]
        if self.hmac_key is not None:
            mac = hmac.new(self.hmac_key, digestmod=hashlib.sha256)
            for p in parts:
                mac.update(p)
            tag = mac.digest()
        else:
            crc = 0
            for p in parts:
                crc = zlib.crc32(p, crc)
            tag = struct.pack(">I", crc)
        parts.append(tag)
        data = b"".join(parts)
        t5 = time.perf_counter()
        header = parse_header(header_bin, limits, vehicle_id=vehicle_id, payload_len=offset)
        tt = tensors.timings
        timings = EncodeTimings(
            prepare_s=tt.prepare_s,
            clip_s=tt.clip_s,
            quantize_s=tt.quantize_s,
            compress_s=tt.compress_s,
            pack_s=t5 - t4,
            total_s=t5 - t_start,
        )
        return EncodedFrame(data, header, tensors.float32_bytes, tensors.raw_bytes, timings)


def _check_frame_fields(vehicle_id: int, seq: int, capture_time: float, send_time: float) -> None:
    if not (0 <= vehicle_id < 1 << 32):
        raise FrameEncodeError(f"vehicle_id {vehicle_id} is not a uint32")
    if not (0 <= seq < 1 << 64):
        raise FrameEncodeError(f"seq {seq} is not a uint64")
    if not (math.isfinite(capture_time) and math.isfinite(send_time)):
        raise FrameEncodeError("capture_time and send_time must be finite")


# --------------------------------------------------------------------------------------------------
# Decoding


_MAX_DETAIL_CHARS = 240  # an error quotes network data, bounded


def _fail(reason: str, detail: str) -> FrameDecodeError:
    if len(detail) > _MAX_DETAIL_CHARS:
        detail = f"{detail[:_MAX_DETAIL_CHARS]}... ({len(detail)} characters)"
    return FrameDecodeError(reason, detail)


def _reject_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


def _deeper_than(value: Any, limit: int) -> bool:
    """Whether lists and maps nest more than ``limit`` levels (iterative: no recursion)."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        children = v.values() if isinstance(v, dict) else v
        if depth > limit:
            return True
        stack.extend((c, depth + 1) for c in children if isinstance(c, (list, dict)))
    return False


def _unpack(buf: bytes | memoryview, max_len: int, max_depth: int, what: str) -> Any:
    """Bounded msgpack: lengths by msgpack's own limits, nesting checked after (msgpack has no
    depth option; its C unpacker stops only at 1024 levels), no extension types."""
    try:
        value = msgpack.unpackb(
            buf,
            raw=False,
            strict_map_key=True,
            use_list=True,
            timestamp=0,
            ext_hook=_reject_ext,
            max_str_len=max_len,
            max_bin_len=max_len,
            max_array_len=max_len,
            max_map_len=max_len,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises ValueError, ExtraData, FormatError, StackError...
        raise _fail(what, f"{what} is not valid bounded msgpack: {type(exc).__name__}") from None
    if isinstance(value, (list, dict)) and _deeper_than(value, max_depth):
        raise _fail(what, f"{what} nests deeper than {max_depth} levels")
    return value


def _int(d: Mapping[str, Any], key: str, lo: int, hi: int, where: str) -> int:
    v = d.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise _fail("header_field", f"{where}{key} must be an int in [{lo}, {hi}], got {quote(v)}")
    return v


def _float(d: Mapping[str, Any], key: str, where: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail("header_field", f"{where}{key} must be a finite number, got {quote(v)}")
    return float(v)


def _pair(v: Any, what: str) -> tuple[float, float] | None:
    if v is None:
        return None
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v)
        or not all(math.isfinite(e) for e in v)
        or v[0] > v[1]
    ):
        raise _fail("header_field", f"{what} must be nil or [low, high] finite, low <= high")
    return (float(v[0]), float(v[1]))


def _str_choice(d: Mapping[str, Any], key: str, choices: tuple[str, ...], where: str = "") -> str:
    v = d.get(key)
    if not isinstance(v, str) or v not in choices:
        raise _fail("header_field", f"{where}{key} must be one of {choices}, got {quote(v)}")
    return v


def parse_header(
    header_bin: bytes | memoryview,
    limits: FrameLimits,
    *,
    vehicle_id: int | None = None,
    payload_len: int | None = None,
) -> FrameHeader:
    """Validate a msgpack header; ``vehicle_id``/``payload_len`` are the prefix's, if known."""
    if len(header_bin) > limits.max_header_bytes:
        raise _fail("header_too_large", f"{len(header_bin)} > {limits.max_header_bytes} bytes")
    h = _unpack(header_bin, limits.max_header_bytes, limits.max_depth, "header_msgpack")
    if not isinstance(h, dict):
        raise _fail("header_field", f"header must be a map, got {type(h).__name__}")
    if set(h) != _HEADER_KEYS:
        missing = sorted(_HEADER_KEYS - set(h))
        extra = [quote(k) for k in sorted(map(str, set(h) - _HEADER_KEYS))[:4]]
        raise _fail("header_field", f"header keys wrong: missing {missing}, unexpected {extra}")
    vid = _int(h, "vehicle", 0, (1 << 32) - 1, "")
    if vehicle_id is not None and vid != vehicle_id:
        raise _fail("header_field", f"header vehicle {vid} != prefix vehicle {vehicle_id}")
    seq = _int(h, "seq", 0, (1 << 64) - 1, "")
    capture_t = _float(h, "capture_t", "")
    send_t = _float(h, "send_t", "")
    split = _int(h, "split", 0, limits.max_split, "")
    precision: Precision = _str_choice(h, "precision", PRECISIONS)  # type: ignore[assignment]
    codec = _str_choice(h, "codec", CODECS)
    level = h["level"]
    if level is not None and (not isinstance(level, int) or isinstance(level, bool)):
        raise _fail("header_field", f"level must be nil or an int, got {quote(level)}")
    filt = _str_choice(h, "filter", FILTERS)
    chunk = _int(h, "chunk", MIN_CHUNK_BYTES, MAX_CHUNK_BYTES, "")
    if chunk % CHUNK_ALIGN:
        raise _fail("header_field", f"chunk {chunk} is not a multiple of {CHUNK_ALIGN} bytes")
    clip_pct = _pair(h["clip_pct"], "clip_pct")
    if clip_pct is not None and not (clip_pct[0] >= 0.0 and clip_pct[1] <= 100.0):
        raise _fail("header_field", f"clip_pct {clip_pct} outside [0, 100]")
    meta_bin = h["meta"]
    if not isinstance(meta_bin, bytes):
        raise _fail("meta", "meta must be msgpack bin")
    if len(meta_bin) > limits.max_meta_bytes:
        raise _fail("meta", f"meta is {len(meta_bin)} bytes; the limit is {limits.max_meta_bytes}")
    meta = _unpack(meta_bin, limits.max_meta_bytes, limits.max_depth, "meta")
    if not isinstance(meta, dict):
        raise _fail("meta", f"meta must be a map, got {type(meta).__name__}")

    tensors_raw = h["tensors"]
    if not isinstance(tensors_raw, list) or not 1 <= len(tensors_raw) <= limits.max_tensors:
        raise _fail("header_field", f"tensors must be a list of 1..{limits.max_tensors} maps")
    wire_dtype = WIRE_DTYPES[precision]
    entries: list[TensorEntry] = []
    names: set[str] = set()
    offset = 0
    decoded_total = 0
    for i, t in enumerate(tensors_raw):
        entry = _parse_tensor(t, i, limits, split, wire_dtype, precision, offset)
        if entry.name in names:
            raise _fail("header_field", f"tensors[{i}].name {quote(entry.name)} repeated")
        names.add(entry.name)
        decoded_total += entry.decoded_length
        if decoded_total > limits.max_raw_bytes:
            raise _fail(
                "raw_too_large",
                f"tensors decode to more than {limits.max_raw_bytes} bytes (float32)",
            )
        _check_chunk_table(entry, t["chunks"], i, codec, chunk, limits)
        entries.append(entry)
        offset += entry.length
    if payload_len is not None and offset != payload_len:
        raise _fail(
            "layout", f"tensors cover {offset} payload bytes, prefix declares {payload_len}"
        )
    return FrameHeader(
        vehicle_id=vid,
        seq=seq,
        capture_time=capture_t,
        send_time=send_t,
        split=split,
        precision=precision,
        codec=codec,
        level=level,
        filter=filt,
        chunk_bytes=chunk,
        clip_percentiles=clip_pct,
        tensors=tuple(entries),
        meta=meta,
    )


def _parse_tensor(
    t: Any, i: int, limits: FrameLimits, split: int, wire_dtype: str, precision: str, offset: int
) -> TensorEntry:
    """One entry of ``tensors``: name, dtype, shape, scale, clip and byte range (not the chunks)."""
    where = f"tensors[{i}]."
    if not isinstance(t, dict) or set(t) != _TENSOR_KEYS:
        raise _fail("header_field", f"tensors[{i}] must be a map with keys {sorted(_TENSOR_KEYS)}")
    name = t["name"]
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise _fail("header_field", f"{where}name {quote(name)} invalid")
    if t["dtype"] != wire_dtype:
        raise _fail(
            "dtype", f"{where}dtype {quote(t['dtype'])}; precision {precision} sends {wire_dtype}"
        )
    shape = t["shape"]
    if (
        not isinstance(shape, list)
        or not 1 <= len(shape) <= limits.max_ndim
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in shape)
    ):
        raise _fail("shape", f"{where}shape {quote(shape)}: need 1..{limits.max_ndim} ints >= 1")
    shape_t = tuple(shape)
    if limits.allowed_shapes is not None:
        want = limits.allowed_shapes.get((split, name))
        if want is None or tuple(want) != shape_t:
            raise _fail(
                "shape", f"{where}{name} shape {quote(shape_t)} not allowed at split {split}"
            )
    if math.prod(shape_t) * 4 > limits.max_raw_bytes:
        raise _fail(
            "raw_too_large",
            f"{where}shape {quote(shape_t)} decodes to more than {limits.max_raw_bytes} bytes",
        )
    scale = _float(t, "scale", where)
    # fp8: stored values reach +-448, so scale * 448 must stay a finite float32.
    if not 0 < scale <= _MAX_FP8_SCALE or (precision != "fp8" and scale != 1.0):
        raise _fail("header_field", f"{where}scale {scale} invalid for {precision}")
    clip_th = _pair(t["clip"], f"{where}clip")
    if t["offset"] != offset:
        raise _fail("layout", f"{where}offset {quote(t['offset'])}, expected {offset}")
    length = _int(t, "length", 0, limits.max_payload_bytes, where)
    chunks = t["chunks"]
    chunks_t = tuple(chunks) if isinstance(chunks, list) else ()
    return TensorEntry(name, wire_dtype, shape_t, scale, clip_th, offset, length, chunks_t)


def _check_chunk_table(
    entry: TensorEntry, chunks: Any, i: int, codec: str, chunk: int, limits: FrameLimits
) -> None:
    """A tensor's chunk sizes against its shape, the codec and the limits (before any byte of
    it is read): one size per chunk of its raw bytes, each at least what the codec needs for
    that many raw bytes (so never 0), summing to its length."""
    where = f"tensors[{i}]."
    raw_len = entry.raw_length
    count = -(-raw_len // chunk)
    if (
        not isinstance(chunks, list)
        or len(chunks) != count
        or not all(isinstance(c, int) and not isinstance(c, bool) for c in chunks)
        or sum(chunks) != entry.length
    ):
        raise _fail("layout", f"{where}chunks must be {count} sizes summing to {entry.length}")
    largest = min(chunk, raw_len)
    if largest > limits.max_chunk_raw_bytes:
        raise _fail(
            "layout",
            f"{where}chunks of {largest} raw bytes exceed {limits.max_chunk_raw_bytes}"
            " (a quarter of max_raw_bytes)",
        )
    last = raw_len - (count - 1) * chunk
    floor_full, floor_last = min_compressed_bytes(codec, chunk), min_compressed_bytes(codec, last)
    for k, c in enumerate(chunks):
        floor = floor_last if k == count - 1 else floor_full
        if c != floor if codec == "none" else c < floor:
            raw = last if k == count - 1 else chunk
            need = "exactly" if codec == "none" else "at least"
            raise _fail(
                "layout", f"{where}chunks[{k}] is {c} bytes; {codec} needs {need} {floor} for {raw}"
            )


class FrameDecoder:
    """Cloud-side decoding with limits and integrity policy.

    ``hmac_keys`` maps vehicle id -> pre-shared key. When it is given, every frame must carry an
    HMAC-SHA256 made with its vehicle's key: CRC-only frames and unknown vehicles are refused.
    Without keys, CRC32 frames are accepted and HMAC frames refused (they cannot be verified).

    Memory: nothing is allocated for a tensor before the whole chunk table is validated (against
    the shapes, the codec's smallest possible chunk and the bytes present) and every chunk's
    framing is checked (:func:`common.codec.compression.check_chunk`); then each chunk is
    decompressed into the float32 output (fp32) or a chunk-sized scratch converted into it, so
    the peak is the output plus about one chunk (``threads`` chunks in parallel). Any failure,
    whatever the input, is a :class:`FrameDecodeError`.
    """

    def __init__(
        self,
        limits: FrameLimits | None = None,
        *,
        hmac_keys: Mapping[int, bytes] | None = None,
        threads: int = 1,
        check_finite: bool = True,
        tag_memo: TagMemo | None = None,
    ) -> None:
        self.limits = limits or FrameLimits()
        self.hmac_keys = dict(hmac_keys) if hmac_keys is not None else None
        # The simulator's: tags its engines computed over these very bytes (tag_memo.py).
        self.tag_memo = tag_memo
        self.check_finite = check_finite
        self._compressor = Compressor(CompressionConfig(codec="none", threads=threads))

    def close(self) -> None:
        self._compressor.close()

    def __enter__(self) -> FrameDecoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def parse(self, data: bytes | bytearray | memoryview) -> tuple[FrameHeader, memoryview]:
        """Check prefix, tag and header; return the header and the (still compressed) payload."""
        try:
            return self._parse(data)
        except FrameDecodeError:
            raise
        except Exception as exc:  # a bug, not the sender's fault: still only our error escapes
            raise _fail("decoder_error", f"{type(exc).__name__} while parsing") from exc

    def decode(self, data: bytes | bytearray | memoryview) -> DecodedFrame:
        """Verified float32 tensors of a frame, or :class:`FrameDecodeError`."""
        try:
            return self._decode(data)
        except FrameDecodeError:
            raise
        except Exception as exc:  # a bug, not the sender's fault: still only our error escapes
            raise _fail("decoder_error", f"{type(exc).__name__} while decoding") from exc

    def _parse(self, data: bytes | bytearray | memoryview) -> tuple[FrameHeader, memoryview]:
        view = memoryview(data).cast("B")
        limits = self.limits
        if len(view) < PREFIX_BYTES + 4:
            raise _fail("truncated", f"{len(view)} bytes is shorter than any frame")
        magic, version, kind, reserved, vid, hlen, plen = _PREFIX.unpack_from(view, 0)
        if magic != MAGIC:
            raise _fail("bad_magic", f"magic {quote(magic)}, expected {MAGIC!r}")
        if version != VERSION:
            raise _fail("bad_version", f"version {version}, this decoder reads {VERSION}")
        if kind not in TAG_BYTES:
            raise _fail("bad_integrity_kind", f"integrity kind {kind}")
        if reserved != 0:
            raise _fail("reserved_nonzero", f"reserved field is {reserved}")
        if hlen > limits.max_header_bytes:
            raise _fail("header_too_large", f"{hlen} > {limits.max_header_bytes} bytes")
        if plen > limits.max_payload_bytes:
            raise _fail("payload_too_large", f"{plen} > {limits.max_payload_bytes} bytes")
        tag_len = TAG_BYTES[kind]
        end = PREFIX_BYTES + hlen + plen
        if end + tag_len != len(view):
            raise _fail(
                "length_mismatch", f"prefix declares {end + tag_len} bytes, frame has {len(view)}"
            )
        body = view[:end]
        tag = bytes(view[end:])
        if self.hmac_keys is not None:
            if kind != KIND_HMAC_SHA256:
                raise _fail("hmac_required", f"vehicle {vid} sent a CRC-only frame")
            key = self.hmac_keys.get(vid)
            if key is None:
                raise _fail("unknown_vehicle", f"no key for vehicle {vid}")
            memo = self.tag_memo
            expected = memo.take(data, end, key) if memo is not None else None
            if expected is None:
                expected = hmac.digest(key, body, "sha256")
            if not hmac.compare_digest(expected, tag):
                raise _fail("bad_hmac", f"HMAC of vehicle {vid}'s frame does not verify")
        elif kind == KIND_HMAC_SHA256:
            raise _fail("no_hmac_key", "frame carries an HMAC but this decoder has no keys")
        elif zlib.crc32(body) != struct.unpack(">I", tag)[0]:
            raise _fail("bad_crc", "CRC32 does not match")
        header = parse_header(
            view[PREFIX_BYTES : PREFIX_BYTES + hlen], limits, vehicle_id=vid, payload_len=plen
        )
        return header, view[PREFIX_BYTES + hlen : end]

    def _decode(self, data: bytes | bytearray | memoryview) -> DecodedFrame:
        header, payload = self._parse(data)
        chunks = {entry.name: _chunk_views(entry, payload) for entry in header.tensors}
        for entry in header.tensors:  # every chunk's framing, before anything is allocated
            raw_sizes = chunk_sizes(entry.raw_length, header.chunk_bytes)
            for k, (c, r) in enumerate(zip(chunks[entry.name], raw_sizes, strict=True)):
                try:
                    check_chunk(header.codec, c, r)
                except CompressionError as exc:
                    raise _fail("decompress", f"tensor {entry.name}, chunk {k}: {exc}") from None
        tensors: dict[str, Any] = {}
        for entry in header.tensors:
            out = self._decode_tensor(header, entry, chunks[entry.name])
            if self.check_finite and not _all_finite(out):
                raise _fail("non_finite", f"tensor {entry.name} holds NaN or inf")
            tensors[entry.name] = _as_torch(out, entry.shape)
        return DecodedFrame(header, tensors)

    def _decode_tensor(
        self, header: FrameHeader, entry: TensorEntry, chunks: list[memoryview]
    ) -> np.ndarray:
        """The float32 values of one tensor, chunk by chunk (1-D)."""
        dtype, codec = entry.dtype, header.codec
        itemsize = ITEMSIZE[dtype]
        raw_sizes = chunk_sizes(entry.raw_length, header.chunk_bytes)
        out = np.empty(entry.elements, np.float32)
        out_bytes = out.view(np.uint8)
        unshuffle = header.filter == "shuffle" and itemsize > 1
        table = fp8_table(entry.scale) if dtype == "float8_e4m3fn" else None

        def work(k: int) -> None:
            a = k * header.chunk_bytes  # every chunk but the last is chunk_bytes long
            size = raw_sizes[k]
            if dtype == "float32" and not unshuffle:  # straight into the output
                decompress_chunk_into(codec, chunks[k], memoryview(out_bytes[a : a + size]))
                return
            scratch = np.empty(size, np.uint8)
            decompress_chunk_into(codec, chunks[k], memoryview(scratch))
            if unshuffle:
                if dtype == "float32":
                    unshuffle_into(out_bytes[a : a + size], scratch, itemsize)
                    return
                plain = np.empty(size, np.uint8)
                unshuffle_into(plain, scratch, itemsize)
                scratch = plain
            dequantize_into(out[a // itemsize : (a + size) // itemsize], scratch, dtype, table)

        try:
            self._compressor.for_each(work, len(raw_sizes), entry.raw_length)
        except (CompressionError, QuantizationError) as exc:
            raise _fail("decompress", f"tensor {entry.name}: {exc}") from None
        return out


def _chunk_views(entry: TensorEntry, payload: memoryview) -> list[memoryview]:
    views = []
    pos = entry.offset
    for c in entry.chunks:
        views.append(payload[pos : pos + c])
        pos += c
    return views


def _all_finite(x: np.ndarray) -> bool:
    """min and max propagate NaN and show +-inf: both finite <=> every element finite (and no
    temporary, unlike ``np.isfinite``)."""
    return bool(np.isfinite(x.min()) and np.isfinite(x.max()))


def _as_torch(x: np.ndarray, shape: tuple[int, ...]) -> Any:
    import torch  # lazy: the codec loads without torch (the cloud's protocol peeks at frames)

    return torch.from_numpy(x).reshape(shape)
