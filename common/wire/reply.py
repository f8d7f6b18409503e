"""Messages besides the feature frame: the cloud's reply, and the vehicle's probe (sans-IO).

Every message here travels like a frame: its bytes are cut into datagrams by
:class:`common.wire.fragments.Fragmenter` (vehicle id and sequence number in the fragment header) and put
back together by :class:`common.wire.fragments.Reassembler`, so a reply bigger than one datagram (a CPM of
several kB, or several CPM segments) works. A reassembled message starts with a 4-byte magic that
says what it is:

- ``b"BSFR"``: a feature frame (:mod:`common.codec.frame`), vehicle to cloud;
- ``b"BSPB"``: a :class:`Probe`, vehicle to cloud, asking "are you there?" while the vehicle runs
  onboard after the cloud went silent;
- ``b"BSRP"``: a :class:`Reply`, cloud to vehicle: the answer to a frame or a probe.

After the magic comes one byte of format version (1) and a msgpack map with string keys. Parsing is
bounded (at most :data:`MAX_REPLY_BYTES` in all, bounded msgpack lengths) and strict (every key
required, types and ranges checked, nothing else allowed); a failure raises :class:`ReplyError`
whose ``reason`` is a short code for drop counters.

Reply fields (times in seconds on the *cloud's* clock, durations in milliseconds):

==============  =====================================================================================
``kind``        ``"frame"`` (answers a feature frame) or ``"pong"`` (answers a probe)
``vehicle``     uint32, the vehicle answered
``seq``         uint64, the sequence number of the frame or probe answered
``status``      :class:`ReplyStatus` (0 = ok); anything else: the cloud did not produce a CPM
``error``       str (at most 200 characters), empty when ok
``cpm``         list of bin: the CPM segments (UPER, each at most :data:`MAX_CPM_BYTES`), empty
                unless ok
``objects``     int, detections in the CPM segments
``arrival``     nil, or map ``first``, ``last`` (arrival times of the first and last fragment),
                ``bytes`` (frame length), ``fragments`` (datagrams of the frame)
``timings``     map name -> ms of the cloud's stages: ``decompression``, ``head``, ``cpm``
                (decompress, compute, encode; the profile's component names)
``queued_ms``   ms between the last fragment's arrival and the start of processing
``sent``        cloud clock when the reply was made (``sent - arrival.last`` is the residence time)
==============  =====================================================================================
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import msgpack

from common.wire.fragments import HEADER_BYTES, fragment_size, wire_bytes

FRAME_MAGIC = b"BSFR"
PROBE_MAGIC = b"BSPB"
REPLY_MAGIC = b"BSRP"
VERSION = 1
#: The largest reply message (all its datagrams reassembled) a vehicle accepts.
MAX_REPLY_BYTES = 1 << 20
#: The largest CPM (UPER bytes of one message or segment): in a reply, on the CPM publish/subscribe
#: socket (:mod:`common.net.transport`) and in the CPM decoder (:mod:`common.perception.cpm`).
MAX_CPM_BYTES = 65535
MAX_CPM_SEGMENTS = 64
MAX_ERROR_CHARS = 200
_MAX_TIMINGS = 16
_PROBE = struct.Struct(">4sBIQd")  # magic, version, vehicle, seq, send time
PROBE_BYTES = _PROBE.size
_REPLY_KEYS = frozenset(
    {
        "kind",
        "vehicle",
        "seq",
        "status",
        "error",
        "cpm",
        "objects",
        "arrival",
        "timings",
        "queued_ms",
        "sent",
    }
)
_ARRIVAL_KEYS = frozenset({"first", "last", "bytes", "fragments"})


class ReplyError(ValueError):
    """A reply or probe was refused. ``reason`` is a short code; the message says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class ReplyStatus(IntEnum):
    OK = 0
    BAD_FRAME = 1  # the frame failed verification or decoding (FrameDecodeError)
    BAD_CONTENT = 2  # a valid frame the model refused (shapes, metadata)
    STALE = 3  # waited in the cloud longer than its deadline; not processed
    SUPERSEDED = 4  # a newer frame of the same vehicle replaced it in the queue
    INCOMPLETE = 5  # fragments were missing when the cloud gave the frame up
    INTERNAL = 6  # the cloud failed while processing it


@dataclass(frozen=True)
class Arrival:
    """When and how a frame reached the cloud (cloud clock)."""

    first: float
    last: float
    bytes: int
    fragments: int

    def wire_bytes(self, header_bytes: int = HEADER_BYTES) -> int:
        """Bytes of all its datagrams: the frame plus one fragment header per datagram."""
        return wire_bytes(self.bytes, self.fragments, header_bytes)

    def first_wire_bytes(self, header_bytes: int = HEADER_BYTES) -> int:
        """Bytes of the first datagram (fragments are of equal size but the last)."""
        return fragment_size(self.bytes, self.fragments) + header_bytes

    def goodput_mbps(self, header_bytes: int = HEADER_BYTES) -> float | None:
        """Rate of the fragment train, Mbit/s, or None when it cannot be measured.

        The first fragment's arrival time already includes its own transmission, so the train
        from the first to the last arrival carries every datagram but the first:
        ``(wire bytes - first datagram) * 8 / (last - first)``. One fragment, or arrivals with no
        time between them, give no sample."""
        span = self.last - self.first
        if self.fragments < 2 or not span > 0:
            return None
        bits = (self.wire_bytes(header_bytes) - self.first_wire_bytes(header_bytes)) * 8
        return bits / span / 1e6


@dataclass(frozen=True)
class Reply:
    kind: str  # "frame" | "pong"
    vehicle_id: int
    seq: int
    status: ReplyStatus = ReplyStatus.OK
    error: str = ""
    cpm: tuple[bytes, ...] = ()
    objects: int = 0
    arrival: Arrival | None = None
    timings: dict[str, float] = field(default_factory=dict)
    queued_ms: float = 0.0
    sent: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == ReplyStatus.OK

    @property
    def cloud_ms(self) -> float:
        return math.fsum(self.timings.values())

    @property
    def residence_ms(self) -> float | None:
        """Time the frame spent in the cloud, from its last fragment to the reply (ms)."""
        if self.arrival is None:
            return None
        return (self.sent - self.arrival.last) * 1e3


@dataclass(frozen=True)
class Probe:
    vehicle_id: int
    seq: int
    sent: float  # vehicle clock


def message_kind(data: bytes | bytearray | memoryview) -> str:
    """``"frame"``, ``"probe"``, ``"reply"`` or ``"unknown"`` from a message's magic."""
    head = bytes(memoryview(data)[:4])
    return {FRAME_MAGIC: "frame", PROBE_MAGIC: "probe", REPLY_MAGIC: "reply"}.get(head, "unknown")


# ------------------------------------------------------------------------------------- probe


def encode_probe(probe: Probe) -> bytes:
    return _PROBE.pack(PROBE_MAGIC, VERSION, probe.vehicle_id, probe.seq, float(probe.sent))


def decode_probe(data: bytes | bytearray | memoryview) -> Probe:
    view = memoryview(data).cast("B")
    if len(view) != PROBE_BYTES:
        raise ReplyError("bad_length", f"a probe is {PROBE_BYTES} bytes, got {len(view)}")
    magic, version, vid, seq, sent = _PROBE.unpack_from(view, 0)
    if magic != PROBE_MAGIC:
        raise ReplyError("bad_magic", f"magic {bytes(magic)!r}, expected {PROBE_MAGIC!r}")
    if version != VERSION:
        raise ReplyError("bad_version", f"version {version}, this reader reads {VERSION}")
    if not math.isfinite(sent):
        raise ReplyError("bad_field", "probe send time is not finite")
    return Probe(vid, seq, sent)


# ------------------------------------------------------------------------------------- reply


def encode_reply(reply: Reply) -> bytes:
    """The reply's bytes; ``ValueError`` if it breaks the format's limits."""
    if reply.kind not in ("frame", "pong"):
        raise ValueError(f"reply kind must be 'frame' or 'pong', got {reply.kind!r}")
    if len(reply.cpm) > MAX_CPM_SEGMENTS:
        raise ValueError(f"{len(reply.cpm)} CPM segments exceed {MAX_CPM_SEGMENTS}")
    if any(len(c) > MAX_CPM_BYTES for c in reply.cpm):
        raise ValueError(f"a CPM segment exceeds {MAX_CPM_BYTES} bytes")
    a = reply.arrival
    body = {
        "kind": reply.kind,
        "vehicle": int(reply.vehicle_id),
        "seq": int(reply.seq),
        "status": int(reply.status),
        "error": reply.error[:MAX_ERROR_CHARS],
        "cpm": [bytes(c) for c in reply.cpm],
        "objects": int(reply.objects),
        "arrival": None
        if a is None
        else {
            "first": float(a.first),
            "last": float(a.last),
            "bytes": int(a.bytes),
            "fragments": int(a.fragments),
        },
        "timings": {str(k): float(v) for k, v in reply.timings.items()},
        "queued_ms": float(reply.queued_ms),
        "sent": float(reply.sent),
    }
    out = REPLY_MAGIC + bytes([VERSION]) + msgpack.packb(body, use_bin_type=True)
    if len(out) > MAX_REPLY_BYTES:
        raise ValueError(f"reply of {len(out)} bytes exceeds {MAX_REPLY_BYTES}")
    return out


_MAX_DETAIL_CHARS = 240  # an error quotes network data, bounded


def _fail(reason: str, detail: str) -> ReplyError:
    if len(detail) > _MAX_DETAIL_CHARS:
        detail = f"{detail[:_MAX_DETAIL_CHARS]}... ({len(detail)} characters)"
    return ReplyError(reason, detail)


def _uint(d: dict[str, Any], key: str, bits: int) -> int:
    v = d[key]
    if type(v) is not int or not 0 <= v < 1 << bits:
        raise _fail("bad_field", f"{key} must be a uint{bits}, got {v!r}")
    return v


def _finite(v: Any, key: str, nonneg: bool = False) -> float:
    if type(v) not in (int, float) or not math.isfinite(v) or (nonneg and v < 0):
        what = "a finite number >= 0" if nonneg else "a finite number"
        raise _fail("bad_field", f"{key} must be {what}, got {v!r}")
    return float(v)


def decode_reply(data: bytes | bytearray | memoryview) -> Reply:
    """Parse a reply (bounded, strict); raise :class:`ReplyError` naming what is wrong."""
    view = memoryview(data).cast("B")
    if len(view) > MAX_REPLY_BYTES:
        raise _fail("too_large", f"{len(view)} bytes exceed {MAX_REPLY_BYTES}")
    if len(view) < 6:
        raise _fail("truncated", f"{len(view)} bytes is shorter than any reply")
    if bytes(view[:4]) != REPLY_MAGIC:
        raise _fail("bad_magic", f"magic {bytes(view[:4])!r}, expected {REPLY_MAGIC!r}")
    if view[4] != VERSION:
        raise _fail("bad_version", f"version {view[4]}, this reader reads {VERSION}")
    try:
        body = msgpack.unpackb(
            view[5:],
            raw=False,
            strict_map_key=True,
            max_str_len=1024,
            max_bin_len=MAX_CPM_BYTES,  # bin values are CPM segments only
            max_array_len=MAX_CPM_SEGMENTS,
            max_map_len=32,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several types (ValueError, ExtraData, ...)
        raise _fail("bad_msgpack", f"{type(exc).__name__}: {exc}") from None
    if not isinstance(body, dict):
        raise _fail("bad_schema", f"the body must be a map, got {type(body).__name__}")
    keys = set(body)
    if keys != _REPLY_KEYS:
        missing, extra = sorted(_REPLY_KEYS - keys), sorted(keys - _REPLY_KEYS, key=str)
        raise _fail("bad_schema", f"missing keys {missing}, unexpected keys {extra}")
    kind = body["kind"]
    if kind not in ("frame", "pong"):
        raise _fail("bad_field", f"kind must be 'frame' or 'pong', got {kind!r}")
    vid = _uint(body, "vehicle", 32)
    seq = _uint(body, "seq", 64)
    try:
        status = ReplyStatus(body["status"])
    except ValueError:
        raise _fail("bad_field", f"unknown status {body['status']!r}") from None
    error = body["error"]
    if not isinstance(error, str) or len(error) > MAX_ERROR_CHARS:
        raise _fail("bad_field", f"error must be a string of at most {MAX_ERROR_CHARS} chars")
    cpm = body["cpm"]
    if not isinstance(cpm, list) or not all(isinstance(c, bytes) and c for c in cpm):
        raise _fail("bad_field", "cpm must be a list of non-empty byte strings")
    objects = _uint(body, "objects", 32)
    arrival = None
    a = body["arrival"]
    if a is not None:
        if not isinstance(a, dict) or set(a) != _ARRIVAL_KEYS:
            raise _fail("bad_field", f"arrival must be a map of {sorted(_ARRIVAL_KEYS)}")
        first, last = _finite(a["first"], "arrival.first"), _finite(a["last"], "arrival.last")
        nbytes, frags = _uint(a, "bytes", 32), _uint(a, "fragments", 32)
        if last < first or nbytes < 1 or not 1 <= frags <= nbytes:
            raise _fail("bad_field", f"inconsistent arrival {a!r}")
        arrival = Arrival(first, last, nbytes, frags)
    timings = body["timings"]
    if not isinstance(timings, dict) or len(timings) > _MAX_TIMINGS:
        raise _fail("bad_field", f"timings must be a map of at most {_MAX_TIMINGS} entries")
    clean = {}
    for k, v in timings.items():
        if not isinstance(k, str) or not 0 < len(k) <= 32:
            raise _fail("bad_field", f"timing name {k!r}")
        clean[k] = _finite(v, f"timings.{k}", nonneg=True)
    return Reply(
        kind=kind,
        vehicle_id=vid,
        seq=seq,
        status=status,
        error=error,
        cpm=tuple(cpm),
        objects=objects,
        arrival=arrival,
        timings=clean,
        queued_ms=_finite(body["queued_ms"], "queued_ms", nonneg=True),
        sent=_finite(body["sent"], "sent"),
    )
