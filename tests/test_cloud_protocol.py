"""The cloud's protocol without sockets, threads or a model: datagrams and ``now`` in, reply
datagrams, events and deadlines out (the live scenarios, with injected time)."""

from __future__ import annotations

import itertools
import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud.events import ComputeFrame, CpmReady, VehicleAdmitted, VehicleForgotten
from cloud.protocol import CloudProtocol, CloudProtocolConfig, ComputeResult, FailureKind
from cloud.settings import CloudSettings
from common.wire.auth import KeyPair
from common.wire.fragments import Fragmenter, Reassembler, ReassemblerConfig, parse_datagram
from common.wire.reply import (
    MAX_CPM_SEGMENTS,
    Arrival,
    Probe,
    Reply,
    ReplyStatus,
    decode_reply,
    encode_probe,
    encode_reply,
)

ROOT = Path(__file__).resolve().parents[1]
A = ("10.0.0.1", 40001)
B = ("10.0.0.2", 40002)
TIMINGS = {"decompression": 1.0, "head": 2.0, "cpm": 0.5}


def frame(vid: int, size: int = 3000) -> bytes:
    """A feature frame as far as the protocol reads one: the codec's 24-byte prefix (magic,
    version, integrity kind, reserved, vehicle id, lengths), then filler."""
    return struct.pack(">4sBBHIIQ", b"BSFR", 2, 0, 0, vid, 0, 0) + bytes(size - 24)


KEYS = {5: bytes(range(32)), 7: bytes(range(32, 64))}


def datagrams(vid: int, seq: int, message: bytes, key: bytes | None = None, size=1400) -> list:
    """The datagrams of ``message`` as vehicle ``vid`` sends them (signed with ``key``)."""
    up = KeyPair.from_psk(key).up if key is not None else None
    return Fragmenter(vid, size, up).fragment(message, seq)


def send(p: CloudProtocol, vid: int, seq: int, message: bytes, addr, now: float, **kw) -> int:
    """All datagrams of ``message`` at ``now`` (or spread by ``gap``), signed with ``key`` if
    given; returns how many."""
    gap = kw.get("gap", 0.0)
    dgrams = datagrams(vid, seq, message, kw.get("key"), kw.get("size", 1400))
    for i, d in enumerate(dgrams):
        p.receive_datagram(d, addr, now + i * gap)
    return len(dgrams)


def probe(p: CloudProtocol, vid: int, seq: int, addr, now: float, key=None) -> None:
    send(p, vid, seq, encode_probe(Probe(vid, seq, 0.0)), addr, now, key=key)


def events(p: CloudProtocol) -> list:
    out = []
    while (ev := p.next_event()) is not None:
        out.append(ev)
    return out


def computes(p: CloudProtocol) -> list[ComputeFrame]:
    return [e for e in events(p) if isinstance(e, ComputeFrame)]


def replies(p: CloudProtocol, now: float, keys=None) -> list[tuple[Reply, object]]:
    """The replies in ``datagrams_to_send``, reassembled per destination and decoded; with
    ``keys``, each datagram must be signed with its vehicle's downlink key."""
    got: dict[object, Reassembler] = {}
    out = []
    for data, dest in p.datagrams_to_send(now):
        d = parse_datagram(data)
        assert d.tagged == (keys is not None)
        if keys is not None:
            assert KeyPair.from_psk(keys[d.vehicle_id]).down.verify(data)
        for ev in got.setdefault(dest, Reassembler()).receive(data, now):
            out.append((decode_reply(ev.data), dest))
    assert all(r.frames_in_flight == 0 for r in got.values()), "a reply came in part"
    return out


def result(vid: int, seq: int, cpm=(b"\x01cpm",), objects: int = 3) -> ComputeResult:
    return ComputeResult(vid, seq, tuple(cpm), objects, dict(TIMINGS))


def test_a_frame_is_computed_once_and_answered_with_its_arrival_and_queued_time():
    p = CloudProtocol()
    data = frame(7, 3000)
    assert send(p, 7, 5, data, A, 10.0, gap=0.01) == 3
    evs = events(p)
    assert evs[0] == VehicleAdmitted(7, A)
    (job,) = [e for e in evs if isinstance(e, ComputeFrame)]
    assert (job.vehicle_id, job.seq, job.data, job.fragments) == (7, 5, data, 3)
    assert (job.first_arrival, job.last_arrival) == (10.0, 10.02)
    assert p.datagrams_to_send(10.02) == []  # nothing is answered before compute
    # A second frame comes while the first computes: it waits for the slot.
    send(p, 7, 6, data, A, 10.05)
    assert computes(p) == []
    p.frame_computed(job.ticket, result(7, 5), now=10.1)
    ((reply, dest),) = replies(p, 10.1)
    assert dest == A and reply.ok and (reply.kind, reply.vehicle_id, reply.seq) == ("frame", 7, 5)
    assert reply.cpm == (b"\x01cpm",) and reply.objects == 3 and reply.timings == TIMINGS
    assert reply.arrival == Arrival(10.0, 10.02, 3000, 3)
    assert reply.queued_ms == 0.0 and reply.sent == 10.1
    evs = events(p)
    assert CpmReady(7, 5, (b"\x01cpm",)) in evs
    (nxt,) = [e for e in evs if isinstance(e, ComputeFrame)]  # the slot went to the next frame
    assert nxt.seq == 6
    p.frame_computed(nxt.ticket, result(7, 6), now=10.3)
    ((reply, _),) = replies(p, 10.3)
    assert reply.seq == 6 and reply.queued_ms == pytest.approx(50.0)  # 10.05 -> 10.1
    st = p.status_report(10.3)
    v = st["vehicles"]["7"]
    assert (v["frames"], v["processed"], v["bytes"]) == (2, 2, 6000)
    assert v["mean_cloud_ms"] == pytest.approx(3.5) and st["processed"] == 2
    assert st["replies_sent"] == 2 and st["drops"] == {} and st["queued"] == st["computing"] == 0


def test_an_incomplete_frame_is_answered_at_its_deadline_with_the_fragments_that_came():
    p = CloudProtocol(CloudProtocolConfig())  # frame timeout 0.5 s
    dgrams = Fragmenter(3, 1400).fragment(frame(3, 5000), 9)  # 4 datagrams
    p.receive_datagram(dgrams[0], A, 1.0)
    p.receive_datagram(dgrams[2], A, 1.1)
    events(p)
    deadline = p.get_timer()
    assert deadline == 1.1 + 0.5
    p.handle_timer(math.nextafter(deadline, 0.0))
    assert p.datagrams_to_send(deadline) == []
    p.handle_timer(deadline)
    ((reply, dest),) = replies(p, deadline)
    assert dest == A and reply.status == ReplyStatus.INCOMPLETE and reply.seq == 9
    assert reply.error == "2 of 4 fragments missing (timeout)"
    per = -(-5000 // 4)
    assert reply.arrival == Arrival(1.0, 1.1, 2 * per, 2)
    assert p.status_report(deadline)["vehicles"]["3"]["errors"] == {"incomplete": 1}


@pytest.mark.parametrize("t0", [0.1, 1.0, 3.7, 1e9 + 0.3, 1.7e9 + 0.123456])
@pytest.mark.parametrize("timeout", [0.1, 0.2, 0.3, 0.5])
def test_timers_fire_exactly_at_their_deadline(t0, timeout):
    reasm = ReassemblerConfig(frame_timeout=timeout, max_frame_age=10.0)
    cfg = CloudProtocolConfig(reassembly=reasm, max_wait_s=timeout * 3)
    p = CloudProtocol(cfg)
    send(p, 1, 0, frame(1, 100), A, t0)  # computing: holds the slot
    (busy,) = computes(p)
    send(p, 1, 1, frame(1, 100), A, t0)  # waits; stale at t0 + 3 * timeout
    p.receive_datagram(Fragmenter(1, 1400).fragment(frame(1, 3000), 2)[0], A, t0)  # incomplete
    due = p.get_timer()
    assert due == t0 + timeout
    p.handle_timer(due)
    ((lost, _),) = replies(p, due)
    assert lost.status == ReplyStatus.INCOMPLETE and lost.seq == 2
    due = p.get_timer()
    assert due == t0 + 3 * timeout
    p.handle_timer(math.nextafter(due, 0.0))
    assert p.datagrams_to_send(due) == []
    p.handle_timer(due)
    ((stale, _),) = replies(p, due)
    assert (stale.status, stale.seq, stale.error) == (ReplyStatus.STALE, 1, "waited too long")
    assert stale.queued_ms == pytest.approx(3e3 * timeout)
    assert p.get_timer() == t0 + cfg.vehicle_idle_s  # only the idle deadline is left
    p.frame_computed(busy.ticket, result(1, 0), due)


def test_a_vehicle_sending_faster_than_the_cloud_computes_supersedes_its_own_frames():
    p = CloudProtocol(CloudProtocolConfig(queue_depth=1))
    send(p, 2, 0, frame(2), A, 0.0)
    (busy,) = computes(p)
    send(p, 2, 1, frame(2), A, 0.1)
    send(p, 2, 2, frame(2), B, 0.3)  # frame 1 is pushed out
    ((reply, dest),) = replies(p, 0.3)
    assert (reply.status, reply.seq, dest) == (ReplyStatus.SUPERSEDED, 1, A)  # its own address
    assert reply.arrival == Arrival(0.1, 0.1, 3000, 3) and reply.queued_ms == pytest.approx(200)
    p.frame_computed(busy.ticket, result(2, 0), 0.4)
    assert [e.seq for e in computes(p)] == [2]
    assert p.status_report(0.4)["vehicles"]["2"]["errors"] == {"superseded": 1}


@pytest.mark.parametrize("n_vehicles", [2, 3])
def test_vehicles_take_turns_so_a_flooding_one_cannot_starve_the_others(n_vehicles):
    p = CloudProtocol(CloudProtocolConfig(queue_depth=2, max_wait_s=100.0))
    send(p, 1, 0, frame(1), A, 0.0)
    (job,) = computes(p)
    for seq in range(1, 30):  # vehicle 1 floods while its first frame computes
        send(p, 1, seq, frame(1), A, 0.01 * seq)
    for vid in range(2, n_vehicles + 1):
        send(p, vid, 0, frame(vid), B, 0.5)
    superseded = [r for r, _ in replies(p, 0.5) if r.status == ReplyStatus.SUPERSEDED]
    assert [r.seq for r in superseded] == list(range(1, 28))  # only its own, oldest first
    order = []
    now = 1.0
    while job is not None:
        order.append((job.vehicle_id, job.seq))
        p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), now)
        now += 0.1
        nxt = computes(p)
        assert len(nxt) <= 1  # one compute slot
        job = nxt[0] if nxt else None
    others = [(v, 0) for v in range(2, n_vehicles + 1)]
    assert order == [(1, 0), (1, 28), *others, (1, 29)]


def test_more_compute_slots_hand_out_more_frames_at_once():
    p = CloudProtocol(CloudProtocolConfig(compute_slots=2))
    for vid in (1, 2, 3):
        send(p, vid, 0, frame(vid), A, 0.0)
    first = computes(p)
    assert [j.vehicle_id for j in first] == [1, 2] and p.computing == 2
    p.frame_failed(first[1].ticket, FailureKind.INTERNAL, "RuntimeError", "boom", 0.2)
    assert [j.vehicle_id for j in computes(p)] == [3]


def test_with_keys_vehicles_beyond_the_limit_are_refused_and_an_idle_one_gives_its_slot_up():
    keys = {vid: bytes([vid]) * 32 for vid in (1, 2, 3)}
    cfg = CloudProtocolConfig(max_vehicles=2, vehicle_idle_s=60.0, keys=keys)
    p = CloudProtocol(cfg)
    for vid in (1, 2, 3):
        probe(p, vid, 10, A, 1.0, key=keys[vid])
    assert [r.vehicle_id for r, _ in replies(p, 1.0, keys)] == [1, 2]  # pongs, at once
    assert p.vehicle_ids == {1, 2} and p.drops == {"too_many_vehicles": 1}
    assert events(p) == [VehicleAdmitted(1, A), VehicleAdmitted(2, A)]
    probe(p, 2, 11, A, 30.0, key=keys[2])
    # After the idle time the least recently heard vehicle gives its slot to a newcomer.
    probe(p, 3, 12, A, 61.0, key=keys[3])
    assert p.vehicle_ids == {2, 3}
    assert events(p) == [VehicleForgotten(1, "idle"), VehicleAdmitted(3, A)]
    # On the timer, too: every silent vehicle is forgotten at its deadline.
    assert p.get_timer() == 30.0 + 60.0
    p.handle_timer(90.0)
    assert p.vehicle_ids == {3} and events(p) == [VehicleForgotten(2, "idle")]
    p.handle_timer(121.0)
    assert p.vehicle_ids == set() and p.get_timer() is None
    assert p.status_report(121.0)["forgotten_vehicles"] == 3


def test_without_keys_a_full_table_evicts_only_a_vehicle_that_is_not_working():
    p = CloudProtocol(CloudProtocolConfig(max_vehicles=2, vehicle_idle_s=60.0))
    probe(p, 1, 10, A, 1.0)
    probe(p, 2, 10, A, 2.0)
    probe(p, 1, 11, A, 3.0)  # vehicle 2 is now the least recently active
    events(p)
    probe(p, 3, 12, B, 4.0)  # both delivered a message within max_frame_age: refused
    assert p.vehicle_ids == {1, 2} and p.drops == {"too_many_vehicles": 1}
    probe(p, 3, 13, B, 7.5)  # vehicle 2 silent for 5.5 s > max_frame_age (5 s): its slot goes
    assert p.vehicle_ids == {1, 3}
    assert events(p) == [VehicleForgotten(2, "evicted"), VehicleAdmitted(3, B)]
    assert [(r.kind, r.vehicle_id, dest) for r, dest in replies(p, 7.5)][-1] == ("pong", 3, B)


def test_without_keys_a_flood_of_fresh_ids_never_evicts_a_vehicle_mid_frame():
    """Row 3 of issue #25: a frame sent in two bursts, fresh ids flooding between them."""
    p = CloudProtocol(CloudProtocolConfig(max_vehicles=4))

    def flood(start: float, sources: int, n: int = 500) -> None:
        for i in range(n):  # 2,000 fresh ids a second, each a first fragment of three
            vid = int(start * 1e4) + i
            (d,) = datagrams(vid, 1, frame(vid))[:1]
            p.receive_datagram(d, ("10.9.0.1", 20000 + i % sources), start + i / 2000)

    for seq, t in ((50, 1.0), (51, 2.0)):  # its first frame (never delivered yet), then another
        parts = datagrams(1, seq, frame(1, 6000))
        for d in parts[:2]:
            p.receive_datagram(d, A, t)
        flood(t, sources=16 if seq == 50 else 128)
        for d in parts[2:]:  # the frame's second burst, within its frame timeout
            p.receive_datagram(d, A, t + 0.3)
        (job,) = computes(p)
        assert 1 in p.vehicle_ids and job.seq == seq
        p.frame_computed(job.ticket, result(1, seq), t + 0.4)
        p.handle_timer(t + 0.9)  # the flood's partial frames expire
    assert p.drops["newcomer:rate"] > 400  # 16 sources: a burst of 4 each, then 2 a second
    assert p.status_report(3.0)["forgotten_vehicles"] > 400  # the flood's ids, each other's
    # A newcomer from its own source is still let in once a slot is free of work.
    probe(p, 7, 1, B, 30.0)
    assert 7 in p.vehicle_ids


def test_without_keys_one_source_admits_new_ids_at_a_bounded_rate():
    p = CloudProtocol(CloudProtocolConfig(max_vehicles=64, newcomer_rate=2.0, newcomer_burst=4))
    for i in range(100):
        probe(p, 100 + i, 1, A, 1.0 + i * 0.01)  # 100 ids in 1 s from one source
    # The burst, then one more in the 0.99 s that follow at 2 a second.
    assert len(p.vehicle_ids) == 4 + 1 and p.drops == {"newcomer:rate": 95}


def test_with_hmac_keys_a_vehicle_without_one_touches_no_state():
    p = CloudProtocol(CloudProtocolConfig(keys=KEYS))
    probe(p, 6, 1, A, 1.0)
    send(p, 6, 2, frame(6), A, 1.0)
    assert p.drops == {"unknown_vehicle": 4} and p.vehicle_ids == set()
    assert events(p) == [] and p.datagrams_to_send(1.0) == [] and p.get_timer() is None
    probe(p, 5, 1, A, 1.0, key=KEYS[5])
    ((reply, _),) = replies(p, 1.0, KEYS)
    assert (reply.kind, reply.vehicle_id, reply.seq) == ("pong", 5, 1)


def test_probes_are_answered_and_mismatched_or_unknown_messages_counted():
    p = CloudProtocol()
    probe(p, 4, 3, A, 1.0)
    ((pong, dest),) = replies(p, 1.0)
    assert (pong.kind, pong.seq, pong.sent, dest) == ("pong", 3, 1.0, A) and pong.arrival is None
    send(p, 4, 4, encode_probe(Probe(4, 99, 0.0)), A, 1.0)  # the probe's seq differs
    send(p, 4, 5, encode_probe(Probe(9, 5, 0.0)), A, 1.0)  # its vehicle differs
    send(p, 4, 6, encode_probe(Probe(4, 6, 0.0))[:-1], A, 1.0)  # truncated
    send(p, 4, 7, b"JUNK" + bytes(10), A, 1.0)
    send(p, 4, 8, encode_reply(Reply("pong", 4, 8)), A, 1.0)  # a reply sent to the cloud
    assert p.datagrams_to_send(1.0) == [] and computes(p) == []
    assert p.drops == {
        "probe:mismatch": 2, "probe:bad_length": 1, "message:unknown": 1, "message:reply": 1,
    }  # fmt: skip
    assert p.status_report(1.0)["vehicles"]["4"]["probes"] == 1


def test_a_frame_claiming_another_vehicle_is_refused_before_compute():
    p = CloudProtocol()
    send(p, 4, 1, frame(9), A, 1.0)  # the frame's prefix says vehicle 9
    assert computes(p) == []
    ((reply, dest),) = replies(p, 1.0)
    assert (reply.status, reply.seq, dest) == (ReplyStatus.BAD_FRAME, 1, A)
    assert "vehicle id" in reply.error and reply.arrival == Arrival(1.0, 1.0, 3000, 3)
    assert p.drops == {"frame:vehicle_mismatch": 1}


@pytest.mark.parametrize(
    ("vid", "seq", "drop"), [(8, 1, "frame:vehicle_mismatch"), (4, 2, "frame:seq_mismatch")]
)
def test_a_computed_frame_whose_header_disagrees_with_its_datagrams_is_a_bad_frame(vid, seq, drop):
    p = CloudProtocol()
    send(p, 4, 1, frame(4), A, 1.0)
    (job,) = computes(p)
    p.frame_computed(job.ticket, result(vid, seq), 1.2)
    ((reply, _),) = replies(p, 1.2)
    assert (reply.status, reply.vehicle_id, reply.seq) == (ReplyStatus.BAD_FRAME, 4, 1)
    assert not reply.cpm and p.drops == {drop: 1}
    assert not [e for e in events(p) if isinstance(e, CpmReady)]  # nothing published
    assert p.status_report(1.2)["processed"] == 0


@pytest.mark.parametrize(
    ("kind", "code", "status", "drop"),
    [
        (FailureKind.BAD_FRAME, "bad_crc", ReplyStatus.BAD_FRAME, "frame:bad_crc"),
        (FailureKind.BAD_CONTENT, "FrameMetaError", ReplyStatus.BAD_CONTENT,
         "content:FrameMetaError"),
        (FailureKind.INTERNAL, "RuntimeError", ReplyStatus.INTERNAL, "internal:RuntimeError"),
        (FailureKind.BAD_FRAME, "a b\n" + "x" * 100, ReplyStatus.BAD_FRAME, "frame:a_b_" + "x" * 36),
    ],
)  # fmt: skip
def test_failed_frames_are_answered_with_their_status_and_counted(kind, code, status, drop):
    p = CloudProtocol()
    send(p, 4, 1, frame(4), A, 1.0)
    (job,) = computes(p)
    p.frame_failed(job.ticket, kind, code, "why " * 100, 1.5)
    ((reply, dest),) = replies(p, 1.5)
    assert (reply.status, reply.seq, dest) == (status, 1, A)
    assert reply.error == ("why " * 100)[:200] and reply.arrival is not None
    assert reply.queued_ms == 0.0 and reply.sent == 1.5  # it did not wait: compute began at once
    assert p.drops == {drop: 1}
    assert p.status_report(1.5)["vehicles"]["4"]["errors"] == {status.name.lower(): 1}
    with pytest.raises(ValueError, match="ticket"):  # each ticket is answered once
        p.frame_failed(job.ticket, kind, code, "again", 1.6)


def test_a_reply_too_large_to_encode_says_so_instead():
    p = CloudProtocol()
    send(p, 4, 1, frame(4), A, 1.0)
    (job,) = computes(p)
    segments = tuple(b"s%d" % i for i in range(MAX_CPM_SEGMENTS + 1))
    p.frame_computed(job.ticket, result(4, 1, cpm=segments), 1.2)
    ((reply, _),) = replies(p, 1.2)
    assert reply.status == ReplyStatus.INTERNAL and "segments" in reply.error
    assert reply.arrival == Arrival(1.0, 1.0, 3000, 3)
    assert p.drops == {"reply:not_encodable": 1}
    assert CpmReady(4, 1, segments) in events(p)  # the CPM itself is still published


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "datagram:too_short"),
        (b"BV\x01", "datagram:too_short"),
        (b"XX" + bytes(40), "datagram:bad_magic"),
        (b"\xab" * 9000, "datagram:too_long"),
        (Fragmenter(66).fragment(bytes(3000), 5)[0][:-10], "datagram:length_mismatch"),
        (b"BV\x02" + Fragmenter(66).fragment(b"x" * 40, 1)[0][3:], "datagram:bad_version"),
        (b"BV\x01\x80" + Fragmenter(66).fragment(b"x" * 40, 1)[0][4:], "datagram:bad_flags"),
    ],
)
def test_malformed_and_oversized_datagrams_are_counted_by_reason(data, reason):
    p = CloudProtocol()
    p.receive_datagram(data, A, 1.0)
    assert p.drops == {reason: 1} and p.vehicle_ids == set()
    assert events(p) == [] and p.datagrams_to_send(1.0) == []


def test_replies_go_to_the_address_each_vehicles_frame_came_from():
    p = CloudProtocol()
    probe(p, 1, 0, ("192.0.2.9", 1), 0.0)  # vehicle 1 was heard from elsewhere before
    replies(p, 0.0)
    send(p, 1, 1, frame(1), A, 1.0)
    send(p, 2, 1, frame(2), B, 1.0)
    for job in computes(p) + computes(p):
        p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), 1.1)
    for job in computes(p):
        p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), 1.2)
    got = {(r.vehicle_id, dest) for r, dest in replies(p, 1.2)}
    assert got == {(1, A), (2, B)}


def test_with_a_fixed_peer_replies_have_no_destination():
    p = CloudProtocol(CloudProtocolConfig(fixed_peer=True))
    probe(p, 1, 0, None, 0.0)  # ZeroMQ carries no source address
    send(p, 1, 1, frame(1), None, 0.0)
    (job,) = computes(p)
    p.frame_computed(job.ticket, result(1, 1), 0.1)
    out = replies(p, 0.1)
    assert [(r.kind, dest) for r, dest in out] == [("pong", None), ("frame", None)]


def test_without_a_peer_a_reply_with_no_address_is_counted_not_sent():
    p = CloudProtocol()
    probe(p, 1, 0, None, 0.0)
    assert p.datagrams_to_send(0.0) == [] and p.drops == {"reply:no_address": 1}


def test_replies_are_fragmented_to_the_configured_datagram_size():
    p = CloudProtocol(CloudProtocolConfig(datagram_size=200))
    send(p, 1, 1, frame(1), A, 0.0)
    (job,) = computes(p)
    p.frame_computed(job.ticket, result(1, 1, cpm=(bytes(1000),)), 0.1)
    out = p.datagrams_to_send(0.1)
    assert len(out) > 5 and all(len(d) <= 200 for d, _ in out)


def test_the_config_follows_the_node_settings():
    s = CloudSettings(insecure=True,
        max_vehicles=3, queue_depth=4, max_wait_ms=250, frame_timeout_s=0.2, max_frame_mb=1,
        vehicle_buffer_mb=2, vehicle_idle_s=9, datagram_size=512, reply_to="udp://127.0.0.1:9",
    )  # fmt: skip
    cfg = CloudProtocolConfig.from_settings(s, keys={1: bytes(32)})
    assert (cfg.max_vehicles, cfg.queue_depth, cfg.max_wait_s) == (3, 4, 0.25)
    assert (cfg.vehicle_idle_s, cfg.datagram_size, cfg.fixed_peer) == (9, 512, True)
    assert cfg.reassembly.frame_timeout == 0.2 and cfg.reassembly.max_frame_bytes == 1 << 20
    assert cfg.reassembly.max_total_bytes == 2 << 20 and cfg.key_ids == {1}
    assert not CloudProtocolConfig.from_settings(
        CloudSettings(insecure=True, listen="udp://0.0.0.0:6000")
    ).fixed_peer
    assert CloudProtocolConfig.from_settings(
        CloudSettings(insecure=True)
    ).fixed_peer  # zmq+udp:// by default
    with pytest.raises(ValueError):
        CloudProtocolConfig(compute_slots=0)


def test_the_protocol_imports_no_model_transport_or_settings():
    code = (
        "import sys, cloud.protocol, cloud.events\n"
        "print(sorted(m for m in ('torch', 'zmq', 'socket', 'typer', 'pydantic', 'matplotlib')"
        " if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------------------- fuzz

FUZZ_REASSEMBLY = ReassemblerConfig(
    frame_timeout=0.3, max_frame_age=1.0, max_frames_in_flight=3,
    max_frame_bytes=4000, max_total_bytes=8000, remember_closed=16,
)  # fmt: skip
FUZZ = CloudProtocolConfig(
    max_vehicles=3, queue_depth=2, max_wait_s=0.5, datagram_size=300, reassembly=FUZZ_REASSEMBLY
)


@st.composite
def datagram_streams(draw):
    """Random bytes, and the datagrams of real messages (frames, probes, junk, oversized)
    from a few vehicles, some cut, flipped, repeated or left out."""
    out = []
    for _ in range(draw(st.integers(1, 30))):
        if draw(st.booleans()):
            out.append(draw(st.binary(max_size=400)))
            continue
        vid = draw(st.integers(0, 5))
        seq = draw(st.integers(0, 6))
        body = draw(
            st.sampled_from(["frame", "alien", "probe", "junk", "big"]).map(
                lambda k, vid=vid, seq=seq: {
                    "frame": frame(vid, 600),
                    "alien": frame(vid + 1, 400),
                    "probe": encode_probe(Probe(vid, seq, 0.0)),
                    "junk": b"BS" + bytes(50),
                    "big": bytes(5000),
                }[k]
            )
        )
        dgrams = Fragmenter(vid, draw(st.sampled_from([64, 250, 1400]))).fragment(body, seq)
        for d in dgrams:
            how = draw(st.sampled_from(["keep", "keep", "keep", "drop", "twice", "cut", "flip"]))
            if how == "cut":
                d = d[: draw(st.integers(0, len(d)))]
            elif how == "flip":
                i = draw(st.integers(0, len(d) - 1))
                d = d[:i] + bytes([d[i] ^ 0xFF]) + d[i + 1 :]
            if how != "drop":
                out.extend([d, d] if how == "twice" else [d])
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=datagram_streams(), steps=st.lists(st.floats(0.0, 0.2), min_size=1, max_size=30))
def test_fuzz_network_input_never_raises_and_state_stays_bounded(stream, steps):
    p = CloudProtocol(FUZZ)
    now = 0.0
    computing: list[ComputeFrame] = []
    for i, data in enumerate(stream):
        now += steps[i % len(steps)]
        p.receive_datagram(data, A if i % 2 else B, now)
        if i % 3 == 0 and (t := p.get_timer()) is not None and t <= now:
            p.handle_timer(now)
        computing += computes(p)
        if computing and i % 4 == 0:  # the model answers now and then
            job = computing.pop(0)
            p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), now)
        for d, dest in p.datagrams_to_send(now):
            assert len(d) <= FUZZ.datagram_size and dest in (A, B)
        report = p.status_report(now)
        assert not any(k.startswith("internal") for k in report["drops"]), report["drops"]
        assert len(report["vehicles"]) <= FUZZ.max_vehicles
        assert report["queued"] <= FUZZ.queue_depth * FUZZ.max_vehicles
        assert report["computing"] <= FUZZ.compute_slots
        for v in report["vehicles"].values():
            assert v["reassembly"]["peak_bytes_in_flight"] <= FUZZ.reassembly.max_total_bytes
    # Every frame handed out for compute is still answerable, and the timer drains everything
    # (answering a frame frees its slot, which may hand out the next queued frame: answer until
    # none is left).
    while computing or (computing := computes(p)):
        job = computing.pop(0)
        p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), now)
    p.handle_timer(now + 1e3)
    assert p.get_timer() is None and p.vehicle_ids == set() and p.computing == 0


def test_a_forgotten_vehicles_waiting_frames_are_answered_stale():
    p = CloudProtocol(CloudProtocolConfig(vehicle_idle_s=0.5, max_wait_s=5.0))
    send(p, 1, 0, frame(1), A, 0.0)
    (busy,) = computes(p)
    send(p, 2, 0, frame(2), B, 0.1)  # waits behind vehicle 1's frame
    p.handle_timer(0.6)  # both fell silent for vehicle_idle_s
    got = replies(p, 0.6)
    assert [(r.vehicle_id, r.status, dest) for r, dest in got] == [(2, ReplyStatus.STALE, B)]
    assert VehicleForgotten(2, "idle") in events(p) and p.vehicle_ids == set()
    p.frame_computed(busy.ticket, result(1, 0), 0.7)  # a forgotten vehicle's frame is answered
    ((reply, dest),) = replies(p, 0.7)
    assert reply.ok and dest == A and computes(p) == []


# ------------------------------------------------------------- authentication, replay, lockouts

EVIL = ("198.51.100.66", 6666)  # the attacker's address


def keyed(**kw) -> CloudProtocol:
    return CloudProtocol(CloudProtocolConfig(keys=KEYS, **kw))


def forgeries(vid: int, seq: int, now_key: bytes | None = None) -> list[bytes]:
    """Datagrams claiming vehicle ``vid``, message ``seq``, that no holder of its key sent:
    unsigned; signed with another key; a tag cut or flipped; a reply of the cloud (signed with
    the vehicle's downlink key) reflected back; first fragments of a huge frame."""
    msg = frame(vid, 3000)
    other = bytes(32)
    out = datagrams(vid, seq, msg)  # unsigned
    out += datagrams(vid, seq, msg, key=other)
    good = datagrams(vid, seq, msg, key=KEYS[vid])
    out += [d[:-1] + bytes([d[-1] ^ 1]) for d in good]
    out += [d[:30] + bytes([d[30] ^ 1]) + d[31:] for d in good]  # payload changed
    down = KeyPair.from_psk(KEYS[vid]).down
    out += Fragmenter(vid, 1400, down).fragment(msg, seq)  # reflected direction
    huge = struct.pack(">2sBBIQIIIH", b"BV", 1, 1, vid, seq, 1 << 30, 0, 1 << 20, 1024)
    out.append(huge + bytes(1024) + bytes(16))  # a huge frame's first fragment, bad tag
    return out


def serve_one(p: CloudProtocol, vid: int, seq: int, now: float, addr=A, **kw):
    """Vehicle ``vid`` sends a signed frame; returns its ComputeFrame (or None)."""
    send(p, vid, seq, frame(vid), addr, now, key=KEYS[vid], **kw)
    jobs = computes(p)
    return jobs[0] if jobs else None


def test_spoofed_datagrams_for_a_keyed_vehicle_change_nothing_it_sees():
    """The issue's finding 3: with keys, forged datagrams for vehicle 5 (on its current and next
    sequence numbers, from the attacker's address) reach no state: its frames are all computed
    and answered at its own address, nothing forged is computed or published, no reply goes to
    the attacker, its queue and reassembler see only its own datagrams."""
    p = keyed(queue_depth=1)
    delivered = []
    real_datagrams = 0
    for k in range(20):
        seq, now = 1000 + k, 1.0 + 0.1 * k
        for d in forgeries(5, seq) + forgeries(5, seq + 1) + forgeries(5, seq + 50):
            p.receive_datagram(d, EVIL, now)
        real_datagrams += send(p, 5, seq, frame(5), A, now, key=KEYS[5], gap=0.001)
        for d in forgeries(5, seq + 1):  # junk on its next sequence number, after it
            p.receive_datagram(d, EVIL, now + 0.01)
        jobs = [e for e in events(p) if isinstance(e, ComputeFrame)]
        assert [(j.vehicle_id, j.seq) for j in jobs] == [(5, seq)]  # only the real frame
        assert p.status_report(now)["queued"] == 0
        p.frame_computed(jobs[0].ticket, result(5, seq), now + 0.05)
        for reply, dest in replies(p, now + 0.05, KEYS):
            assert dest == A  # never the attacker
            delivered.append((reply.seq, reply.status))
        assert all(not isinstance(e, ComputeFrame) for e in events(p))
    assert delivered == [(1000 + k, ReplyStatus.OK) for k in range(20)]
    st = p.status_report(3.0)
    v = st["vehicles"]["5"]
    assert v["processed"] == 20 and v["errors"] == {}
    assert v["reassembly"]["datagrams"] == real_datagrams and v["reassembly"]["lost"] == {}
    assert set(st["drops"]) == {"auth:no_tag", "auth:bad_tag"}
    # Only the idle deadline is left, from its last real datagram: forgeries refresh nothing.
    assert p.get_timer() == pytest.approx(2.9 + 0.002 + 60.0)


def test_a_captured_signed_frame_replayed_after_any_amount_of_junk_is_refused():
    p = keyed()
    captured = datagrams(5, 77, frame(5), key=KEYS[5])
    for d in captured:
        p.receive_datagram(d, A, 1.0)
    (job,) = computes(p)
    p.frame_computed(job.ticket, result(5, 77), 1.1)
    replies(p, 1.1, KEYS)
    for i in range(5000):  # junk on every sequence number around it cannot flush the window
        p.receive_datagram(datagrams(5, 70 + i % 100, b"junk" * 10)[0], EVIL, 1.2)
    for d in captured + captured[:1]:  # the whole frame again, and any one datagram of it
        p.receive_datagram(d, EVIL, 2.0)
    assert computes(p) == [] and p.datagrams_to_send(2.0) == []
    assert p.drops["replay:closed"] == len(captured) + 1 and p.drops["auth:no_tag"] == 5000
    # Also after the vehicle has sent more than a window of messages since: too old.
    p2 = keyed(replay_window=4)
    for d in captured:
        p2.receive_datagram(d, A, 1.0)
    for seq in range(78, 83):
        probe(p2, 5, seq, A, 1.5, key=KEYS[5])
    events(p2)
    p2.datagrams_to_send(1.5)
    p2.receive_datagram(captured[0], EVIL, 2.0)
    assert p2.drops == {"replay:old": 1} and computes(p2) == []


def test_a_message_in_flight_passes_the_window_and_its_replayed_datagrams_are_duplicates():
    p = keyed()
    dgrams = datagrams(5, 10, frame(5, 5000), key=KEYS[5])  # 4 datagrams
    p.receive_datagram(dgrams[0], A, 1.0)
    p.receive_datagram(dgrams[0], EVIL, 1.01)  # replayed while in flight: a duplicate, nothing more
    probe(p, 5, 11, A, 1.02, key=KEYS[5])  # a newer message meanwhile
    for d in dgrams[1:]:
        p.receive_datagram(d, A, 1.03)
    (job,) = computes(p)
    assert job.seq == 10 and job.fragments == 4
    st = p.status_report(1.03)
    assert st["vehicles"]["5"]["reassembly"]["drops"] == {"duplicate": 1} and st["drops"] == {}


def test_the_window_outlives_the_slot_and_a_restarted_vehicle_starts_above_it():
    p = keyed(vehicle_idle_s=1.0)
    captured = datagrams(5, 500, frame(5), key=KEYS[5])
    for d in captured[:2]:  # the frame is in flight when the vehicle falls silent
        p.receive_datagram(d, A, 0.0)
    p.handle_timer(5.0)
    assert p.vehicle_ids == set() and VehicleForgotten(5, "idle") in events(p)
    for d in captured:  # all of it replayed later: its frame was closed when forgotten
        p.receive_datagram(d, EVIL, 6.0)
    assert p.vehicle_ids == set() and p.drops == {"replay:closed": len(captured)}
    # The vehicle restarts: its sequence numbers start at its start time in microseconds.
    restart = int(7.0 * 1e6)
    assert serve_one(p, 5, restart, 7.0) is not None and p.vehicle_ids == {5}


def test_with_keys_spoofed_ids_cannot_take_slots():
    p = keyed(max_vehicles=2)
    for vid in range(1000):  # unknown ids, and the known ones without their keys
        for d in datagrams(vid, 1, encode_probe(Probe(vid, 1, 0.0)), key=bytes(32)):
            p.receive_datagram(d, EVIL, 1.0)
    assert p.vehicle_ids == set() and p.get_timer() is None and events(p) == []
    assert p.drops == {"unknown_vehicle": 998, "auth:bad_tag": 2}
    assert serve_one(p, 5, 1, 2.0) is not None and serve_one(p, 7, 1, 2.0) is None  # one slot
    assert p.vehicle_ids == {5, 7}


def test_without_keys_a_new_and_a_restarted_vehicle_are_served_while_spoofed_ids_flood():
    """The issue's finding 4: one datagram per spoofed id used to hold a slot for a minute.
    Now new ids from one source are admitted at a bounded rate (issue #25), so the flood takes
    few slots: vehicles that keep sending keep theirs, and a newcomer from its own source gets
    one."""
    p = CloudProtocol(CloudProtocolConfig(max_vehicles=16, queue_depth=4))
    spoof = itertools.count(10_000)
    now = 0.0

    def flood(n: int) -> None:
        for _ in range(n):
            vid = next(spoof)
            p.receive_datagram(datagrams(vid, 1, encode_probe(Probe(vid, 1, 0.0)))[0], EVIL, now)

    flood(16)  # the table is full of spoofed ids
    served = {1: 0, 2: 0}
    first_seq = {1: 0, 2: 0}
    for k in range(30):
        now = 1.0 + 0.1 * k
        if k == 15:
            first_seq[1] = 10**12  # vehicle 1 restarts: new sequence numbers
        for vid in (1, 2) if k >= 5 else (1,):  # vehicle 2 is new, from the sixth cycle
            msg = frame(vid, 3000)
            for d in datagrams(vid, first_seq[vid] + k, msg):
                flood(6)  # spoofed ids between every two of its datagrams
                p.receive_datagram(d, A if vid == 1 else B, now)
        for job in computes(p):
            p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), now)
            served[job.vehicle_id] += 1
        for job in computes(p):
            p.frame_computed(job.ticket, result(job.vehicle_id, job.seq), now)
            served[job.vehicle_id] += 1
    assert served == {1: 30, 2: 25}
    assert "too_many_vehicles" not in p.drops and p.drops["newcomer:rate"] > 900
    assert len(p.vehicle_ids) < 16  # the spoofed ones, admitted 2 a second


def test_replies_and_pongs_are_signed_with_the_vehicles_downlink_key():
    p = keyed()
    probe(p, 7, 1, A, 1.0, key=KEYS[7])
    send(p, 7, 2, frame(7), A, 1.0, key=KEYS[7])
    (job,) = computes(p)
    p.frame_computed(job.ticket, result(7, 2), 1.1)
    out = p.datagrams_to_send(1.1)
    down, up = KeyPair.from_psk(KEYS[7]).down, KeyPair.from_psk(KEYS[7]).up
    assert len(out) == 2 and all(down.verify(d) and not up.verify(d) for d, _ in out)


def test_without_keys_tagged_datagrams_are_refused_and_with_keys_untagged_ones():
    p = CloudProtocol()
    send(p, 5, 1, frame(5), A, 1.0, key=KEYS[5])
    assert p.drops == {"auth:no_key": 3} and p.vehicle_ids == set()
    p = keyed()
    send(p, 5, 1, frame(5), A, 1.0)
    assert p.drops == {"auth:no_tag": 3} and p.vehicle_ids == set()
    with pytest.raises(ValueError):  # no room for a tag
        CloudProtocolConfig(keys=KEYS, datagram_size=46)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=datagram_streams(), steps=st.lists(st.floats(0.0, 0.2), min_size=1, max_size=30))
def test_fuzz_keyed_network_input_never_raises_and_forged_input_touches_no_state(stream, steps):
    """The fuzz stream (unsigned, as an attacker without keys sends it) against a keyed
    protocol: nothing raises, nothing is admitted, queued or answered."""
    p = CloudProtocol(
        CloudProtocolConfig(
            keys={vid: bytes([vid + 1]) * 16 for vid in range(6)}, max_vehicles=3,
            datagram_size=300, reassembly=FUZZ_REASSEMBLY,
        )
    )  # fmt: skip
    now = 0.0
    for i, data in enumerate(stream):
        now += steps[i % len(steps)]
        p.receive_datagram(data, EVIL, now)
    assert p.vehicle_ids == set() and events(p) == [] and p.datagrams_to_send(now) == []
    assert not any(k.startswith("internal") for k in p.drops), p.drops


def test_after_a_cloud_restart_frames_captured_before_are_refused_once_the_vehicle_is_heard():
    captured = datagrams(5, 150, frame(5), key=KEYS[5])  # from before the restart
    p = keyed()  # the restarted cloud: no window yet
    job = serve_one(p, 5, 200, 1.0)
    assert job is not None
    for d in captured:
        p.receive_datagram(d, EVIL, 1.1)
    assert p.drops == {"replay:closed": len(captured)} and computes(p) == []
    assert p.status_report(1.1)["authenticated"] is True
