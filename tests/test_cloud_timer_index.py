"""The cloud's timer index (a heap of per-vehicle deadlines, lazily invalidated) against the scan it
replaced: the same timer after every step, and the same replies, events, drops and counters from
``handle_timer`` visiting only the vehicles that are due."""

from __future__ import annotations

import math
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud.protocol import CloudProtocol, CloudProtocolConfig, ComputeResult, _reassembler_config
from common.wire.auth import KeyPair
from common.wire.fragments import Fragmenter


class ScanCloud(CloudProtocol):
    """The protocol with the timer as it was: every vehicle scanned on every call."""

    def get_timer(self) -> float | None:
        best = self._queue.next_deadline()
        idle = math.inf
        for v in self._vehicles.values():
            d = v.reassembler.next_deadline()
            if d is not None and (best is None or d < best):
                best = d
            if v.last_seen < idle:
                idle = v.last_seen
        if self._vehicles:
            d = idle + self.config.vehicle_idle_s
            if best is None or d < best:
                best = d
        return best

    def handle_timer(self, now: float) -> None:
        for vehicle in list(self._vehicles.values()):
            for lost in self._expire_reassembly(vehicle.reassembler, now):
                self._close_message(vehicle.vehicle_id, lost.seq)
                self._lost(vehicle, lost, vehicle.addr, now)
        for job in self._queue.expire(now):
            self._stale(job, now)
        for vehicle in list(self._vehicles.values()):
            if now >= vehicle.last_seen + self.config.vehicle_idle_s:
                self._forget(vehicle.vehicle_id, "idle", now)
        self._schedule(now)


def _frame(vid: int, size: int) -> bytes:
    return struct.pack(">4sBBHIIQ", b"BSFR", 2, 0, 0, vid, 0, 0) + bytes(max(0, size - 24))


VIDS = range(1, 7)
KEYS = {vid: bytes([vid]) * 32 for vid in VIDS}
# (vehicle, seq, frame size, fragments to send (a prefix, or all), gap between them, advance)
step = st.one_of(
    st.tuples(
        st.just("send"),
        st.sampled_from(list(VIDS)),
        st.integers(0, 12),
        st.integers(30, 9000),
        st.integers(0, 8),
        st.sampled_from([0.0, 0.001, 0.05, 0.3]),
    ),
    st.tuples(st.just("timer")),
    st.tuples(st.just("advance"), st.sampled_from([0.0, 0.01, 0.2, 0.49, 0.5, 1.0, 3.0, 7.0])),
    st.tuples(st.just("compute")),
)


def _drive(p: CloudProtocol, steps, keys) -> list:
    """Run ``steps`` on ``p``; everything observable, in order."""
    out: list = []
    now = 1000.0
    computing: list = []
    ups = {vid: Fragmenter(vid, 1400, KeyPair.from_psk(k).up) for vid, k in keys.items()}
    for s in steps:
        if s[0] == "send":
            _, vid, seq, size, k, gap = s
            dgrams = ups[vid].fragment(_frame(vid, size), seq)
            for d in dgrams[: k if k else None]:
                p.receive_datagram(d, ("link", vid), now)
                now += gap
        elif s[0] == "timer":
            t = p.get_timer()
            if t is not None:
                now = max(now, t)
                p.handle_timer(now)
        elif s[0] == "advance":
            now += s[1]
            p.handle_timer(now)
        elif s[0] == "compute" and computing:
            ev = computing.pop(0)
            p.frame_computed(ev.ticket, ComputeResult(ev.vehicle_id, ev.seq, (), 0, {}), now)
        while (ev := p.next_event()) is not None:
            out.append(("event", repr(ev)))
            if type(ev).__name__ == "ComputeFrame":
                computing.append(ev)
        out.append(("timer", p.get_timer()))
        out.extend(("datagram", d) for d in p.datagrams_to_send(now))
    out.append(("status", p.status_report(now), p.drops))
    return out


def _config(**kw) -> CloudProtocolConfig:
    return CloudProtocolConfig(
        max_vehicles=4,
        vehicle_idle_s=kw.pop("idle", 5.0),
        max_wait_s=0.3,
        reassembly=_reassembler_config(0.5),
        keys=KEYS,
        **kw,
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(step, min_size=1, max_size=40), st.sampled_from([0.2, 1.0, 5.0]))
def test_index_gives_the_scans_timer_and_outputs(steps, idle) -> None:
    fast = _drive(CloudProtocol(_config(idle=idle)), steps, KEYS)
    scan = _drive(ScanCloud(_config(idle=idle)), steps, KEYS)
    assert fast == scan


def test_index_stays_bounded() -> None:
    """Stale entries are dropped: the heap stays within a few entries per vehicle."""
    p = CloudProtocol(_config(idle=60.0))
    ups = {vid: Fragmenter(vid, 1400, KeyPair.from_psk(k).up) for vid, k in KEYS.items()}
    now = 0.0
    for seq in range(400):
        for vid in (1, 2, 3):
            for d in ups[vid].fragment(_frame(vid, 5000), seq)[:2]:
                p.receive_datagram(d, ("link", vid), now)
                now += 0.001
                p.get_timer()
    assert len(p._deadline_heap) <= 4 * len(p._deadlines) + 64
    assert p.get_timer() == ScanCloud.get_timer(p)
