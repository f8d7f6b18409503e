"""The emulated vehicle's frames for the simulator: re-stamped from a template, tagged when needed.

An emulated frame of one vehicle and configuration differs from the next only in three header
fields: ``seq``, ``capture_t`` and ``send_t``, which msgpack writes at fixed width (a uint64 from
2**32 on, a float64 always), and in its tag (HMAC-SHA256 over everything before it).
:class:`FrameTemplate` seals one frame with probe values through the real
:meth:`~common.codec.frame.FrameEncoder.seal`, finds the three fields in its header (each probe's
encoding occurs there exactly once), and writes each frame's values there; it checks itself once
against a fresh seal and is otherwise not used (:meth:`FrameTemplate.stamp` returns None: the
caller seals). A :class:`StampedFrame` is the frame: its length is known, and its bytes are made
as they are sliced, the tag the first time a slice reaches it. A simulated frame whose last
datagrams the cell drops never needs its tag; the bytes of any slice are those of the frame
:meth:`~common.codec.frame.FrameEncoder.seal` makes (``tests/test_stamped_frames.py``).
"""

from __future__ import annotations

import hashlib
import hmac
import math
from collections.abc import Mapping
from typing import Any

import msgpack

from common.codec.frame import EncodedTensors, FrameEncoder
from common.codec.tag_memo import TagMemo

#: Probe values: seq as wide as a live one (from 2**32 on: uint64), times of distinct bit patterns.
_PROBE = {
    "seq": 0x5EED_0123_4567_89AB,
    "capture_time": 1_712_345_678.25,
    "send_time": 1_712_345_678.5,
}
_CHECK = {"seq": 0x7FFF_0000_1111_2222, "capture_time": 1_799_999_999.125, "send_time": 1.8e9}
_FIELDS = ("seq", "capture_time", "send_time")
_SEQ_MIN, _SEQ_END = 1 << 32, 1 << 64  # the uint64 encoding's range


def _packed(name: str, value: Any) -> bytes:
    return msgpack.packb(int(value) if name == "seq" else float(value), use_bin_type=True)


class StampedFrame:
    """A sealed frame made as it is sliced: ``head`` (prefix and header), ``body`` (the tensors'
    bytes), then the tag, computed on first use from ``mac`` (a keyed HMAC, copied). With a
    ``memo`` (and ``mac``'s ``key``), the whole frame's bytes are remembered there with their tag
    when made (:mod:`common.codec.tag_memo`), for the decoder in this process."""

    __slots__ = ("_body", "_h", "_hb", "_head", "_key", "_mac", "_memo", "_n", "_tag")

    def __init__(
        self,
        head: bytes,
        body: bytes,
        mac: hmac.HMAC,
        memo: TagMemo | None = None,
        key: bytes | None = None,
    ) -> None:
        self._head = head
        self._body = body
        self._mac = mac
        self._memo = memo if key is not None else None
        self._key = key
        self._tag: bytes | None = None
        self._h = len(head)  # where the body starts
        self._hb = self._h + len(body)  # where the tag starts
        self._n = self._hb + mac.digest_size

    def __len__(self) -> int:
        return self._n

    @property
    def tagged(self) -> bool:
        """Whether the tag was computed (a slice reached it)."""
        return self._tag is not None

    def tag(self) -> bytes:
        if self._tag is None:
            mac = self._mac.copy()
            mac.update(self._head)
            mac.update(self._body)
            self._tag = mac.digest()
        return self._tag

    def __getitem__(self, s: slice) -> bytes:
        if not isinstance(s, slice):
            raise TypeError("a stamped frame is sliced, not indexed")
        a, b, step = s.indices(self._n)
        if step != 1:
            raise ValueError("a stamped frame is sliced with step 1")
        head, body = self._head, self._body
        h, hb = self._h, self._hb
        if h <= a and b <= hb:  # within the body (most slices)
            return body[a - h : b - h]
        parts = []
        if a < h:
            parts.append(head[a : min(b, h)])
        if b > h and a < hb:
            parts.append(body[max(a, h) - h : min(b, hb) - h])
        if b > hb:
            parts.append(self.tag()[max(a, hb) - hb : b - hb])
        return b"".join(parts)

    def __bytes__(self) -> bytes:
        tag = self.tag()
        data = b"".join((self._head, self._body, tag))
        if self._memo is not None:
            assert self._key is not None
            self._memo.remember(data, self._hb, self._key, tag)
        return data


class FrameTemplate:
    """One vehicle's frames of one set of tensors (see the module docstring)."""

    def __init__(
        self,
        encoder: FrameEncoder,
        tensors: EncodedTensors,
        *,
        vehicle_id: int,
        meta: Mapping[str, Any],
        tag_memo: TagMemo | None = None,
    ) -> None:
        self._encoder = encoder
        self._memo: TagMemo | None = None  # set after the self-check (whose bytes are not sent)
        self._tensors = tensors
        self._vehicle_id = vehicle_id
        self._meta = meta
        self._body = b"".join(tensors.chunks)
        key = encoder.hmac_key
        self._mac = hmac.new(key, digestmod=hashlib.sha256) if key is not None else None
        self._head: bytes | None = None
        self._spans: list[tuple[int, int]] = []  # per field: its offset and width in the head
        if self._mac is not None:
            self._find()
        self._memo = tag_memo

    def _seal(self, values: Mapping[str, Any]) -> bytes:
        return self._encoder.seal(
            self._tensors, vehicle_id=self._vehicle_id, meta=self._meta, **values
        ).data

    def _find(self) -> None:
        assert self._mac is not None
        ref = self._seal(_PROBE)
        h = len(ref) - len(self._body) - self._mac.digest_size
        if h <= 0 or ref[h : h + len(self._body)] != self._body:
            return
        head = ref[:h]
        spans = []
        for name in _FIELDS:
            enc = _packed(name, _PROBE[name])
            at = head.find(enc)
            if at < 0 or head.find(enc, at + 1) >= 0:
                return
            spans.append((at, len(enc)))
        self._head, self._spans = head, spans
        check = self.stamp(**_CHECK)
        if check is None or bytes(check) != self._seal(_CHECK):
            self._head, self._spans = None, []

    @property
    def stamped(self) -> bool:
        """Whether frames are re-stamped (else :meth:`stamp` returns None)."""
        return self._head is not None

    def stamp(self, *, seq: int, capture_time: float, send_time: float) -> StampedFrame | None:
        """The frame of these values, or None where the template cannot make it (not found, or
        values that the seal refuses or encodes at another width: the caller seals them)."""
        head = self._head
        if head is None or self._mac is None:
            return None
        if not (_SEQ_MIN <= seq < _SEQ_END and math.isfinite(capture_time)):
            return None
        if not math.isfinite(send_time):
            return None
        values = (seq, capture_time, send_time)
        out = bytearray(head)
        for (at, width), name, value in zip(self._spans, _FIELDS, values, strict=True):
            enc = _packed(name, value)
            if len(enc) != width:
                return None
            out[at : at + width] = enc
        return StampedFrame(bytes(out), self._body, self._mac, self._memo, self._encoder.hmac_key)
