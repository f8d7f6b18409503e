"""The cloud's reply and the vehicle's probe: round trips, fragmentation, bounded strict parsing."""

from __future__ import annotations

import contextlib

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.net import status, transport
from common.perception import cpm
from common.wire.fragments import Fragmenter, FrameComplete, Reassembler, fragment_count, wire_bytes
from common.wire.reply import (
    MAX_CPM_BYTES,
    MAX_REPLY_BYTES,
    REPLY_MAGIC,
    Arrival,
    Probe,
    Reply,
    ReplyError,
    ReplyStatus,
    decode_probe,
    decode_reply,
    encode_probe,
    encode_reply,
    message_kind,
)


def _reply(**kw) -> Reply:
    base = dict(
        kind="frame",
        vehicle_id=7,
        seq=123456789012,
        status=ReplyStatus.OK,
        cpm=(b"\x01\x02" * 10, b"\x03" * 5),
        objects=12,
        arrival=Arrival(first=100.0, last=100.25, bytes=50_000, fragments=37),
        timings={"decompression": 1.5, "head": 20.25, "cpm": 0.75},
        queued_ms=3.0,
        sent=100.30,
    )
    base.update(kw)
    return Reply(**base)


def test_round_trip():
    r = _reply()
    data = encode_reply(r)
    assert data[:4] == REPLY_MAGIC and message_kind(data) == "reply"
    assert decode_reply(data) == r
    assert decode_reply(data).cloud_ms == pytest.approx(22.5)
    assert decode_reply(data).residence_ms == pytest.approx(50.0)


def test_error_and_pong_round_trip():
    e = _reply(status=ReplyStatus.STALE, error="waited too long", cpm=(), objects=0)
    assert decode_reply(encode_reply(e)) == e and not e.ok
    p = Reply("pong", 3, 9, sent=5.0)
    assert decode_reply(encode_reply(p)) == p


def test_reply_bigger_than_a_datagram_is_fragmented_and_reassembled():
    big = _reply(cpm=tuple(bytes([i]) * 6000 for i in range(1, 5)))  # 24 kB of CPM
    data = encode_reply(big)
    dgrams = Fragmenter(7, 1400).fragment(data, big.seq)
    assert len(dgrams) > 1 and max(map(len, dgrams)) <= 1400
    ra = Reassembler()
    events = [e for i, d in enumerate(dgrams) for e in ra.receive(d, 1.0 + i * 1e-3)]
    assert len(events) == 1 and isinstance(events[0], FrameComplete)
    assert decode_reply(events[0].data) == big


def test_goodput_leaves_out_the_first_datagram():
    # 10 fragments of a 14000-byte frame: 1400 bytes each plus the 30-byte fragment header.
    a = Arrival(first=10.0, last=10.01, bytes=14_000, fragments=10)
    assert a.wire_bytes() == 14_300 and a.first_wire_bytes() == 1430
    assert a.goodput_mbps() == pytest.approx((14_300 - 1430) * 8 / 0.01 / 1e6)
    assert Arrival(10.0, 10.0, 14_000, 10).goodput_mbps() is None  # no time between arrivals
    assert Arrival(10.0, 10.5, 900, 1).goodput_mbps() is None  # one fragment: no train


def test_probe_round_trip_and_errors():
    p = Probe(5, 77, 1234.5)
    data = encode_probe(p)
    assert message_kind(data) == "probe" and decode_probe(data) == p
    with pytest.raises(ReplyError, match="bad_length"):
        decode_probe(data + b"x")
    with pytest.raises(ReplyError, match="bad_magic"):
        decode_probe(b"XXXX" + data[4:])
    with pytest.raises(ReplyError, match="bad_version"):
        decode_probe(data[:4] + b"\x09" + data[5:])


def _body(**changes):
    body = msgpack.unpackb(encode_reply(_reply())[5:], raw=False)
    body.update(changes)
    return body


def _raw(body) -> bytes:
    return REPLY_MAGIC + b"\x01" + msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize(
    ("data", "reason", "text"),
    [
        (b"BSR", "truncated", "shorter"),
        (b"XXXX\x01\x80", "bad_magic", "magic"),
        (REPLY_MAGIC + b"\x02\x80", "bad_version", "version 2"),
        (REPLY_MAGIC + b"\x01\xc1", "bad_msgpack", "Error"),
        (REPLY_MAGIC + b"\x01\x93\x01\x02\x03", "bad_schema", "map"),
        (_raw({**_body(), "extra": 1}), "bad_schema", "unexpected keys \\['extra'\\]"),
        (_raw({k: v for k, v in _body().items() if k != "seq"}), "bad_schema", "missing keys"),
        (_raw(_body(kind="nope")), "bad_field", "kind"),
        (_raw(_body(vehicle=-1)), "bad_field", "vehicle"),
        (_raw(_body(seq=1.5)), "bad_field", "seq"),
        (_raw(_body(status=99)), "bad_field", "status"),
        (_raw(_body(cpm=["text"])), "bad_field", "cpm"),
        (_raw(_body(cpm=[b""])), "bad_field", "cpm"),
        (
            _raw(_body(arrival={"first": 2.0, "last": 1.0, "bytes": 5, "fragments": 1})),
            "bad_field",
            "inconsistent",
        ),
        (_raw(_body(arrival={"first": 1.0})), "bad_field", "arrival"),
        (_raw(_body(timings={"head": float("nan")})), "bad_field", "timings.head"),
        (_raw(_body(timings={"head": -1.0})), "bad_field", "timings.head"),
        (_raw(_body(sent=float("inf"))), "bad_field", "sent"),
        (_raw(_body(error="x" * 300)), "bad_field", "error"),
        (b"\x00" * (MAX_REPLY_BYTES + 1), "too_large", "exceed"),
    ],
)
def test_bad_replies_are_refused_with_a_reason(data, reason, text):
    with pytest.raises(ReplyError, match=text) as info:
        decode_reply(data)
    assert info.value.reason == reason


def test_encoder_refuses_what_the_decoder_would():
    with pytest.raises(ValueError, match="kind"):
        encode_reply(_reply(kind="other"))
    with pytest.raises(ValueError, match="segments"):
        encode_reply(_reply(cpm=(b"x",) * 65))
    with pytest.raises(ValueError, match=f"exceeds {MAX_CPM_BYTES} bytes"):
        encode_reply(_reply(cpm=(b"x" * (MAX_CPM_BYTES + 1),)))


def test_errors_quote_a_crafted_reply_bounded():
    with pytest.raises(ReplyError) as info:
        decode_reply(_raw(_body(kind="k" * 1000)))
    assert info.value.reason == "bad_field" and "kind must be" in str(info.value)
    assert len(str(info.value)) < 400 and "characters)" in str(info.value)


def test_a_cpm_segment_is_bounded_by_the_cpm_limit():
    ok = _reply(cpm=(b"x" * MAX_CPM_BYTES,))
    assert decode_reply(encode_reply(ok)) == ok
    body = _body(cpm=[b"x" * (MAX_CPM_BYTES + 1)])
    with pytest.raises(ReplyError) as info:
        decode_reply(_raw(body))
    assert info.value.reason == "bad_msgpack"
    assert MAX_CPM_BYTES < MAX_REPLY_BYTES


def test_limits_have_one_name_each():
    assert cpm.MAX_CPM_BYTES is MAX_CPM_BYTES == 65535  # one CPM, wherever it is bounded
    assert transport.MAX_CPM_BYTES is MAX_CPM_BYTES
    assert not hasattr(transport, "CPM_MAX_BYTES")
    # A status message is not a reply: its bounds have names of their own.
    assert not hasattr(status, "MAX_REPLY_BYTES") and not hasattr(status, "MAX_REQUEST_BYTES")
    assert status.MAX_STATUS_REPLY_BYTES == 4 << 20 and status.MAX_STATUS_REQUEST_BYTES == 4096
    assert MAX_REPLY_BYTES == 1 << 20


def test_arrival_wire_bytes_is_the_wire_size_function():
    for n in (1, 1370, 1371, 14_000, 200_000):
        k = fragment_count(n)
        a = Arrival(0.0, 1.0, n, k)
        assert a.wire_bytes() == wire_bytes(n, k) == Fragmenter(0).wire_bytes(n)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_ever_raise_reply_error(junk):
    for data in (junk, REPLY_MAGIC + b"\x01" + junk):
        with contextlib.suppress(ReplyError):
            decode_reply(data)
