"""Datagram fragmentation and sans-IO reassembly: layout, loss, duplication, reordering, bounds."""

from __future__ import annotations

import contextlib
import random
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.wire.fragments import (
    DEFAULT_DATAGRAM_BYTES,
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    PART_OVERHEAD_BYTES,
    DatagramError,
    DropReason,
    Fragmenter,
    FrameComplete,
    FrameLost,
    LossReason,
    Reassembler,
    ReassemblerConfig,
    check_datagram_size,
    fragment_count,
    fragment_size,
    parse_datagram,
    wire_bytes,
)


def _frame(n: int, seed: int = 0) -> bytes:
    return random.Random(seed).randbytes(n)


def test_header_layout_and_sizes():
    frame = _frame(10_000)
    dgs = Fragmenter(0xA1B2C3D4, 1200).fragment(frame, seq=2**40 + 5)
    assert HEADER_BYTES == 30
    assert len(dgs) == -(-10_000 // 1170)
    assert all(len(d) <= 1200 for d in dgs)
    magic, ver, flags, vid, seq, flen, idx, cnt, n = struct.unpack_from(">2sBBIQIIIH", dgs[3])
    assert (magic, ver, flags, vid, seq, flen, idx, cnt) == (
        b"BV", 1, 0, 0xA1B2C3D4, 2**40 + 5, 10_000, 3, len(dgs))  # fmt: skip
    assert n == len(dgs[3]) - 30
    sizes = [len(d) - 30 for d in dgs]
    assert len(set(sizes[:-1])) == 1 and 1 <= sizes[-1] <= sizes[0]
    assert b"".join(d[30:] for d in dgs) == frame


def test_size_limits():
    assert DEFAULT_DATAGRAM_BYTES <= 1500 - 40 - 8  # fits a 1500-byte MTU over IPv6 and UDP
    assert MAX_DATAGRAM_BYTES == 8190  # ZeroMQ UDP's limit, the wire layer's
    with pytest.raises(ValueError, match="datagram_size"):
        Fragmenter(1, 8193)
    with pytest.raises(ValueError, match="datagram_size"):
        Fragmenter(1, 30)
    with pytest.raises(ValueError, match="frame length"):
        Fragmenter(1).fragment(b"", 0)
    big = Fragmenter(1, MAX_DATAGRAM_BYTES).fragment(_frame(100_000), 0)
    assert max(len(d) for d in big) <= MAX_DATAGRAM_BYTES


def test_in_order_delivery_and_arrival_times():
    frame = _frame(5000)
    r = Reassembler()
    dgs = Fragmenter(3, 1000).fragment(frame, 9)
    events = []
    for i, d in enumerate(dgs):
        events += r.receive(d, now=10.0 + 0.01 * i)
    assert len(events) == 1 and isinstance(events[0], FrameComplete)
    ev = events[0]
    assert (ev.vehicle_id, ev.seq, ev.data, ev.fragments) == (3, 9, frame, len(dgs))
    assert ev.first_arrival == 10.0 and ev.last_arrival == pytest.approx(
        10.0 + 0.01 * (len(dgs) - 1)
    )
    assert r.bytes_in_flight == 0 and r.frames_in_flight == 0


def test_late_fragments_of_finished_and_expired_frames_are_dropped():
    r = Reassembler(ReassemblerConfig(frame_timeout=0.1))
    dgs = Fragmenter(1, 200).fragment(_frame(1000), 1)
    for d in dgs:
        r.receive(d, 0.0)
    assert r.receive(dgs[0], 0.01) == []
    assert r.stats.drops == {"late": 1}
    # An incomplete frame expires; its stragglers are late, not a new frame.
    dgs2 = Fragmenter(1, 200).fragment(_frame(1000), 2)
    r.receive(dgs2[0], 1.0)
    (lost,) = r.poll(1.2)
    assert (lost.seq, lost.reason, lost.missing, lost.received) == (2, LossReason.TIMEOUT, 5, 1)
    assert r.receive(dgs2[1], 1.3) == []
    assert r.stats.drops == {"late": 2} and r.frames_in_flight == 0


def test_expiry_detected_on_receive_and_max_age():
    cfg = ReassemblerConfig(frame_timeout=0.1, max_frame_age=0.25)
    r = Reassembler(cfg)
    dgs = Fragmenter(1, 100).fragment(_frame(2000), 1)
    assert r.next_deadline() is None
    r.receive(dgs[0], 0.0)
    assert r.next_deadline() == pytest.approx(0.1)
    for i in range(1, 6):  # steady trickle keeps the frame alive until its maximum age
        assert r.receive(dgs[i], 0.05 * i) == []
    assert r.next_deadline() == pytest.approx(0.25)
    events = r.receive(dgs[6], 0.3)
    assert len(events) == 1 and events[0].reason == LossReason.MAX_AGE
    assert r.stats.drops == {"late": 1}
    assert r.stats.frames_lost == {"max_age": 1}


def test_interleaved_vehicles():
    frames = {
        (v, s): _frame(3000 + 17 * v + s, seed=v * 100 + s) for v in range(4) for s in range(3)
    }
    dgs = []
    for (v, s), f in frames.items():
        dgs += Fragmenter(v, 500).fragment(f, s)
    random.Random(5).shuffle(dgs)
    r = Reassembler()
    done = {}
    for d in dgs:
        for ev in r.receive(d, 0.0):
            done[(ev.vehicle_id, ev.seq)] = ev.data
    assert done == frames


def test_inconsistent_and_oversized_frames():
    r = Reassembler(ReassemblerConfig(max_frame_bytes=5000, max_total_bytes=10_000))
    a = Fragmenter(1, 500).fragment(_frame(2000), 1)
    b = Fragmenter(1, 400).fragment(_frame(2100), 1)  # same key, different length and count
    r.receive(a[0], 0.0)
    r.receive(b[0], 0.0)
    assert r.stats.drops == {"inconsistent": 1}
    r.receive(Fragmenter(2, 500).fragment(_frame(6000), 1)[0], 0.0)
    assert r.stats.drops["frame_too_large"] == 1


def test_eviction_by_frame_count_and_bytes():
    r = Reassembler(ReassemblerConfig(max_frames_in_flight=2, max_frame_bytes=3000,
                                      max_total_bytes=3500))  # fmt: skip
    frags = [Fragmenter(1, 1030).fragment(_frame(3000, s), s) for s in range(4)]
    assert r.receive(frags[0][0], 0.0) == []
    assert r.receive(frags[1][0], 0.1) == []
    (ev,) = r.receive(frags[2][0], 0.2)  # third frame: the oldest goes
    assert (ev.seq, ev.reason) == (0, LossReason.EVICTED_FRAMES)
    r.receive(frags[1][1], 0.3)  # 3 fragments held (3 x 1128 bytes charged); a 4th exceeds 3500
    (ev,) = r.receive(frags[2][1], 0.4)
    assert (ev.seq, ev.reason) == (1, LossReason.EVICTED_BYTES)
    assert r.bytes_in_flight == 2 * (1000 + PART_OVERHEAD_BYTES)  # frame 2's two fragments
    (done,) = r.receive(frags[2][2], 0.5)
    assert done.data == _frame(3000, 2)
    assert r.stats.peak_bytes_in_flight <= 3500


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frame_len=st.integers(1, 6000),
    datagram_size=st.integers(31, 700),
    data=st.data(),
)
def test_property_complete_exactly_when_all_fragments_arrive(frame_len, datagram_size, data):
    frame = _frame(frame_len, seed=frame_len)
    dgs = Fragmenter(9, datagram_size).fragment(frame, 77)
    n = len(dgs)
    kept = data.draw(st.lists(st.booleans(), min_size=n, max_size=n), label="kept")
    dups = data.draw(st.lists(st.integers(0, n - 1), max_size=n), label="dups")
    delivered = [dgs[i] for i in range(n) if kept[i]] + [dgs[i] for i in dups]
    order = data.draw(st.permutations(range(len(delivered))), label="order")
    # room for the largest frame in its smallest fragments, each charged its bookkeeping
    cfg = ReassemblerConfig(max_frame_bytes=8000, max_total_bytes=8000 + 6000 * PART_OVERHEAD_BYTES)
    r = Reassembler(cfg)
    events = []
    for step, k in enumerate(order):
        events += r.receive(delivered[k], now=step * 1e-3)
        assert r.bytes_in_flight <= cfg.max_total_bytes
        assert r.bytes_in_flight <= frame_len + n * PART_OVERHEAD_BYTES
        assert r.frames_in_flight <= 1
    arrived = {i for i in range(n) if kept[i]} | set(dups)
    events += r.poll(now=100.0)
    assert len(events) == (1 if arrived else 0)
    if len(arrived) == n:
        (ev,) = events
        assert isinstance(ev, FrameComplete) and ev.data == frame
    elif arrived:
        (ev,) = events
        assert isinstance(ev, FrameLost)
        assert (ev.received, ev.missing, ev.fragments) == (len(arrived), n - len(arrived), n)
    assert r.bytes_in_flight == 0 and r.frames_in_flight == 0
    # Every datagram is accounted for: used, or dropped for a stated reason.
    drops = r.stats.drops
    assert r.stats.datagrams == len(delivered)
    used = len(arrived)
    assert sum(drops.values()) == len(delivered) - used
    assert set(drops) <= {"duplicate", "late"}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), max_frames=st.integers(1, 4), total=st.integers(6000, 12000))
def test_property_many_frames_lossy_within_bounds(data, max_frames, total):
    cfg = ReassemblerConfig(max_frames_in_flight=max_frames, max_frame_bytes=2000,
                            max_total_bytes=total, frame_timeout=0.05)  # fmt: skip
    frames = {}
    dgs = []
    for v in range(3):
        for s in range(3):
            f = _frame(data.draw(st.integers(1, 2000)), seed=v * 10 + s)
            frames[(v, s)] = f
            for d in Fragmenter(v, data.draw(st.integers(100, 600))).fragment(f, s):
                if data.draw(st.integers(0, 9)) > 0:  # ~10 % loss
                    dgs.append(d)
                    if data.draw(st.integers(0, 9)) == 0:  # ~10 % duplicated
                        dgs.append(d)
    order = data.draw(st.permutations(range(len(dgs))))
    r = Reassembler(cfg)
    outcome = {}
    now = 0.0
    for k in order:
        now += data.draw(st.sampled_from([0.0, 0.001, 0.02, 0.06]))
        for ev in r.receive(dgs[k], now) + r.poll(now):
            key = (ev.vehicle_id, ev.seq)
            if isinstance(ev, FrameComplete):
                assert ev.data == frames[key]  # never a wrong frame
                assert key not in outcome or outcome[key] == "lost"
                outcome[key] = "complete"
            else:
                outcome.setdefault(key, "lost")
        assert r.bytes_in_flight <= total and r.frames_in_flight <= max_frames
        assert r.stats.peak_bytes_in_flight <= total
    for ev in r.poll(now + 10):
        outcome.setdefault((ev.vehicle_id, ev.seq), "lost")
    assert r.bytes_in_flight == 0
    # Every frame of which anything arrived ends up reported.
    keys_seen = {(parse_datagram(d).vehicle_id, parse_datagram(d).seq) for d in dgs}
    assert keys_seen <= set(outcome)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=9000))
def test_fuzz_datagram_parser(data):
    try:
        d = parse_datagram(data)
    except DatagramError as exc:
        assert isinstance(exc.reason, DropReason)
    else:
        assert HEADER_BYTES + len(d.payload) == len(data)
    r = Reassembler(ReassemblerConfig(max_frame_bytes=1 << 16, max_total_bytes=1 << 16))
    events = r.receive(data, 0.0) + r.receive(data, 0.0)
    assert all(isinstance(e, FrameComplete) for e in events)  # only a valid 1-fragment frame
    assert r.bytes_in_flight <= 1 << 16
    # Twice the same datagram: dropped twice, or used once and then a duplicate / late drop.
    assert sum(r.stats.drops.values()) + r.frames_in_flight + r.stats.frames_completed == 2


@settings(max_examples=300, deadline=None)
@given(
    fields=st.tuples(
        st.sampled_from([b"BV", b"XX"]), st.sampled_from([1, 2]), st.sampled_from([0, 1]),
        st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1),
        st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**16 - 1),
    ),
    body=st.binary(max_size=600),
)  # fmt: skip
def test_fuzz_structured_headers(fields, body):
    """Headers with plausible fields: only DatagramError, and memory bounded by the config."""
    dg = struct.pack(">2sBBIQIIIH", *fields) + body
    r = Reassembler(ReassemblerConfig(max_frame_bytes=4096, max_total_bytes=4096))
    with contextlib.suppress(DatagramError):
        parse_datagram(dg)
    for _ in range(2):
        r.receive(dg, 0.0)
    assert r.bytes_in_flight <= 4096
    assert sum(r.stats.drops.values()) + r.frames_in_flight + r.stats.frames_completed >= 1


def test_drop_reasons_are_counted():
    r = Reassembler()
    good = Fragmenter(1, 100).fragment(_frame(500), 1)[0]
    cases = {
        "too_short": good[:30],
        "too_long": good + bytes(9000),
        "bad_magic": b"XX" + good[2:],
        "bad_version": good[:2] + b"\x02" + good[3:],
        "bad_flags": good[:3] + b"\x80" + good[4:],
        "length_mismatch": good + b"\x00",
        "bad_count": good[:24] + struct.pack(">I", 0) + good[28:],
        "bad_fragment_size": struct.pack(">2sBBIQIIIH", b"BV", 1, 0, 1, 1, 500, 0, 6, 10)
        + bytes(10),
    }
    for reason, dg in cases.items():
        with pytest.raises(DatagramError) as info:
            parse_datagram(dg)
        assert info.value.reason.value == reason
        assert r.receive(dg, 0.0) == []
    assert r.stats.drops == dict.fromkeys(cases, 1)


def test_tiny_fragments_are_charged_their_bookkeeping():
    # A sender cutting a frame into 1-byte fragments would hold ~100x more memory than its bytes:
    # every stored fragment is charged PART_OVERHEAD_BYTES, so such a frame does not fit the bound.
    r = Reassembler(ReassemblerConfig(max_frame_bytes=10_000, max_total_bytes=100_000))
    tiny = Fragmenter(3, HEADER_BYTES + 1).fragment(_frame(5000), 1)
    assert len(tiny) == 5000
    for d in tiny[:100]:
        assert r.receive(d, 0.0) == []
    assert r.stats.drops == {"frame_too_large": 100} and r.bytes_in_flight == 0
    ok = Fragmenter(3, 1400).fragment(_frame(5000), 2)
    for d in ok[:-1]:
        r.receive(d, 0.0)
    held = sum(len(d) - HEADER_BYTES for d in ok[:-1])
    assert r.bytes_in_flight == held + len(ok[:-1]) * PART_OVERHEAD_BYTES


_adversarial = st.builds(
    lambda vid, seq, flen, index, count, body: (
        struct.pack(">2sBBIQIIIH", b"BV", 1, 0, vid, seq, flen, index, count, len(body)) + body
    ),
    vid=st.integers(0, 3),
    seq=st.integers(0, 5),
    flen=st.integers(0, 3000),
    index=st.integers(0, 12),
    count=st.integers(0, 12),
    body=st.binary(min_size=0, max_size=400),
)


@settings(max_examples=300, deadline=None)
@given(stream=st.lists(_adversarial, min_size=1, max_size=40), times=st.data())
def test_fuzz_well_formed_but_adversarial_datagrams(stream, times):
    """Valid magic, version and length with arbitrary frame fields, many vehicles and frames:
    every datagram is used or dropped for a reason, completed frames have their declared length,
    and the bounds hold throughout."""
    cfg = ReassemblerConfig(max_frames_in_flight=3, max_frame_bytes=2500, max_total_bytes=6000)
    r = Reassembler(cfg)
    now = 0.0
    for dg in stream:
        now += times.draw(st.sampled_from([0.0, 0.01, 0.3, 2.0]))
        for ev in r.receive(dg, now):
            assert isinstance(ev, FrameComplete | FrameLost)
            if isinstance(ev, FrameComplete):  # completed by this datagram: its declared length
                d = parse_datagram(dg)
                assert (ev.vehicle_id, ev.seq, len(ev.data)) == (d.vehicle_id, d.seq, d.frame_len)
        assert all(isinstance(ev, FrameLost) for ev in r.poll(now))
        assert r.bytes_in_flight <= cfg.max_total_bytes
        assert r.frames_in_flight <= cfg.max_frames_in_flight
    assert r.stats.datagrams == len(stream)
    assert set(r.stats.drops) <= {reason.value for reason in DropReason}


# ------------------------------------------------------------------------------- wire sizes


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    frame_len=st.integers(1, 40_000),
    datagram_size=st.integers(HEADER_BYTES + 1, MAX_DATAGRAM_BYTES),
)
def test_wire_size_is_what_the_fragmenter_puts_on_the_wire(frame_len, datagram_size):
    frag = Fragmenter(3, datagram_size)
    dgrams = frag.fragment(_frame(frame_len, seed=frame_len), seq=1)
    count = fragment_count(frame_len, datagram_size)
    assert len(dgrams) == count == frag.count(frame_len)
    assert sum(map(len, dgrams)) == wire_bytes(frame_len, count) == frag.wire_bytes(frame_len)
    assert max(map(len, dgrams)) <= datagram_size
    assert len(dgrams[0]) - HEADER_BYTES == fragment_size(frame_len, count)


def test_wire_size_examples():
    # 1400-byte datagrams carry 1370 payload bytes: 200 kB take 146 datagrams.
    assert fragment_count(200_000) == 146 == fragment_count(200_000, DEFAULT_DATAGRAM_BYTES)
    assert wire_bytes(200_000, 146) == 200_000 + 30 * 146
    assert fragment_count(1370) == 1 and fragment_count(1371) == 2
    # Bigger datagrams: fewer headers for the same frame.
    assert fragment_count(200_000, 8190) == 25
    assert wire_bytes(200_000, fragment_count(200_000, 8190)) < wire_bytes(200_000, 146)
    assert wire_bytes(10, 1, header_bytes=0) == 10


def test_wire_size_refuses_what_the_format_cannot_carry():
    for bad in (HEADER_BYTES, MAX_DATAGRAM_BYTES + 1):
        with pytest.raises(ValueError, match="datagram_size must be in"):
            fragment_count(100, bad)
        with pytest.raises(ValueError, match="datagram_size must be in"):
            Fragmenter(1, bad)
    assert check_datagram_size(HEADER_BYTES + 1) == HEADER_BYTES + 1
    for bad in (0, 1 << 32):
        with pytest.raises(ValueError, match="frame length"):
            fragment_count(bad)
