"""The link shaper's driver: sockets and the wall clock around :mod:`common.wire.link_model`.

Datagrams from vehicles go through the uplink model to the cloud, the cloud's replies through the
downlink model back to the vehicle they answer. With ``udp://`` on both sides the shaper works like a
NAT: each vehicle address gets its own cloud-facing socket, so replies find their way back and one
shaper serves several vehicles (who share the modelled link, as cars in one cell would). With
``zmq+udp://`` there are no source addresses, and the configured peers are used instead.

All scheduling is the model's; this module only reads sockets, stamps arrival times on the link's
time axis (0 = the shaper's start, where the traces start), sends what is due and keeps statistics.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

from common.net.status import StatusResponder
from common.net.transport import Address, DatagramEndpoint, open_endpoint, parse_url, wait_readable
from common.wire.link_model import LinkPipe, RateMeter
from link.settings import LinkSettings

RECV_BATCH = 256  # datagrams read from one socket per wake-up before looking at deadlines
MAX_WAIT_S = 0.05  # the loop wakes at least this often (signals, reports, status)
SUMMARY_SECONDS = 3600  # per-second rows kept in the exit summary, per direction


class LatencyStats:
    """Mean, max and percentiles over a bounded window of recent samples (seconds in, ms out)."""

    def __init__(self, keep: int = 100_000) -> None:
        self._recent: deque[float] = deque(maxlen=keep)
        self.count = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self._recent.append(seconds)
        self.count += 1
        self.total += seconds
        self.max = max(self.max, seconds)

    def as_dict(self) -> dict[str, float | int]:
        if not self.count:
            return {"count": 0}
        a = np.asarray(self._recent) * 1e3
        return {
            "count": self.count,
            "mean_ms": self.total / self.count * 1e3,
            "p50_ms": float(np.percentile(a, 50)),
            "p95_ms": float(np.percentile(a, 95)),
            "max_ms": self.max * 1e3,
        }


@dataclass
class Direction:
    """One direction: its model with payloads, rate meter and statistics."""

    name: str
    description: str
    pipe: LinkPipe[tuple[bytes, Any]]
    meter: RateMeter
    added: LatencyStats = field(default_factory=LatencyStats)  # send time - receive time
    lateness: LatencyStats = field(default_factory=LatencyStats)  # send time - model's delivery
    dropped: dict[str, int] = field(default_factory=dict)  # drops of the driver (not the model)
    reported_upto: int = 0

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def summary(self) -> dict[str, Any]:
        return {
            "rate": self.description,
            "model": self.pipe.model.counters.as_dict(),
            "forwarded": self.pipe.popped,
            "forwarded_bytes": self.pipe.popped_bytes,
            "in_flight_at_exit": len(self.pipe),
            "driver_dropped": dict(self.dropped),
            "rate_accuracy": self.meter.accuracy(),
            "added_latency": self.added.as_dict(),
            "shaper_lateness": self.lateness.as_dict(),
        }


@dataclass
class CloudSide:
    """A cloud-facing endpoint and the vehicle its replies go to (None: the configured peer)."""

    endpoint: DatagramEndpoint
    vehicle: Address | None
    last_used: float


class Shaper:
    """Relays datagrams both ways through two link models. ``run()`` until ``stop()``."""

    def __init__(
        self,
        settings: LinkSettings,
        clock: Callable[[], float] = time.monotonic,
        log: TextIO = sys.stderr,
    ) -> None:
        self.settings = settings
        self._clock = clock
        self._log = log
        self._stopping = False
        self.up = self._direction("up")
        self.down = self._direction("down")
        self._nat = parse_url(settings.cloud).scheme == "udp" and settings.cloud_listen is None
        self._closers: list[Callable[[], None]] = []
        self.vehicle_ep = open_endpoint(settings.vehicle_listen, settings.vehicle_peer)
        self._closers.append(self.vehicle_ep.close)
        self._vehicle_has_peer = settings.vehicle_peer is not None
        self._clouds: dict[Address | None, CloudSide] = {}
        if not self._nat:
            ep = open_endpoint(settings.cloud_listen, settings.cloud)
            self._clouds[None] = CloudSide(ep, None, 0.0)
        self.status: StatusResponder | None = None
        if settings.status:
            self.status = StatusResponder(settings.status, self.snapshot)
            self._closers.append(self.status.close)
        self.t0 = self._clock()
        self.wall_start = time.time()

    def _direction(self, name: str) -> Direction:
        cfg, desc = self.settings.link_config(name)  # type: ignore[arg-type]
        pipe: LinkPipe[tuple[bytes, Any]] = LinkPipe(cfg)
        meter = RateMeter(cfg.schedule)
        pipe.model.busy_listener = meter.busy
        return Direction(name, desc, pipe, meter)

    # -- time and control -----------------------------------------------------------------------

    def now(self) -> float:
        return self._clock() - self.t0

    def stop(self, *_: object) -> None:
        self._stopping = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGINT, self.stop)
        signal.signal(signal.SIGTERM, self.stop)

    # -- the loop ------------------------------------------------------------------------------

    def _cloud_for(self, vehicle: Address | None, now: float) -> CloudSide | None:
        if not self._nat:
            side = self._clouds[None]
            if vehicle is not None:  # one shared cloud socket: replies go to the latest vehicle
                side.vehicle = vehicle
            return side
        side = self._clouds.get(vehicle)
        if side is None:
            if len(self._clouds) >= self.settings.max_peers:
                idle = [
                    k
                    for k, s in self._clouds.items()
                    if now - s.last_used > self.settings.peer_idle_s
                ]
                if not idle:
                    return None
                self._clouds.pop(idle[0]).endpoint.close()
            side = CloudSide(open_endpoint(None, self.settings.cloud), vehicle, now)
            self._clouds[vehicle] = side
        side.last_used = now
        return side

    def _ingest(self, d: Direction, data: bytes, route: Any, now: float) -> None:
        if d.pipe.in_flight_bytes + len(data) > self.settings.max_in_flight_bytes:
            d.drop("in_flight_cap")
            return
        d.pipe.push((data, route), len(data), now)

    def _deliver(self, d: Direction, send: Callable[[bytes, Any], bool]) -> None:
        now = self.now()
        for item in d.pipe.pop_due(now):
            data, route = item.item
            ok = send(data, route)
            sent = self.now()
            o = item.offer
            if not ok:
                d.drop("send_failed")
            d.added.add(sent - o.arrival_s)
            d.lateness.add(max(0.0, sent - o.delivery_s))
            # Bytes left the serialiser over [start, departure], shifted by how late we really sent.
            shift = sent - o.delivery_s
            d.meter.record(o.size_bytes, o.start_s + shift, o.departure_s + shift)

    def _send_up(self, data: bytes, vehicle: Address | None) -> bool:
        side = self._cloud_for(vehicle, self.now())
        if side is None:
            self.up.drop("too_many_vehicles")
            return True
        return side.endpoint.send(data)

    def _send_down(self, data: bytes, vehicle: Address | None) -> bool:
        if self._vehicle_has_peer or vehicle is None:
            if not self._vehicle_has_peer:
                self.down.drop("no_route")
                return True
            return self.vehicle_ep.send(data)
        return self.vehicle_ep.send(data, vehicle)

    def step(self) -> None:
        """Wait for input or the next deadline (at most MAX_WAIT_S), then move what is due."""
        now = self.now()
        pending = (self.up.pipe.next_deadline(), self.down.pipe.next_deadline())
        deadlines = [t for t in pending if t is not None]
        wait = min([MAX_WAIT_S, *(t - now for t in deadlines)])
        clouds = list(self._clouds.values())
        handles: list[Any] = [self.vehicle_ep, *(c.endpoint for c in clouds)]
        if self.status is not None:
            handles.append(self.status)
        ready = wait_readable(handles, max(0.0, wait)) if wait > 0 else list(range(len(handles)))
        if 0 in ready:
            for _ in range(RECV_BATCH):
                got = self.vehicle_ep.recv(0)
                if got is None:
                    break
                self._ingest(self.up, got[0], got[1], self.now())
        for i, side in enumerate(clouds, start=1):
            if i not in ready:
                continue
            for _ in range(RECV_BATCH):
                got = side.endpoint.recv(0)
                if got is None:
                    break
                self._ingest(self.down, got[0], side.vehicle, self.now())
        self._deliver(self.up, self._send_up)
        self._deliver(self.down, self._send_down)
        if self.status is not None:
            self.status.handle(0)

    def run(self) -> dict[str, Any]:
        """Relay until stopped (or ``duration_s``); returns the summary."""
        s = self.settings
        self._say(
            f"link: vehicles {s.vehicle_listen} <-> cloud {s.cloud}; "
            f"up {self.up.description}, delay {s.up_delay_ms:g} ms, jitter {s.up_jitter_ms:g} ms, "
            f"loss {s.up_loss:g}; down {self.down.description}, delay {s.down_delay_ms:g} ms, "
            f"jitter {s.down_jitter_ms:g} ms, loss {s.down_loss:g}"
            + (f"; status {self.status.url}" if self.status else "")
        )
        next_report = s.report_interval_s
        try:
            while not self._stopping:
                self.step()
                now = self.now()
                if s.duration_s is not None and now >= s.duration_s:
                    break
                if now >= next_report:
                    self._report(now)
                    next_report += s.report_interval_s
        finally:
            summary = self.summary()
            self.close()
        return summary

    # -- reporting -----------------------------------------------------------------------------

    def _close_seconds(self, now: float) -> None:
        s = self.settings
        for d, delay, jitter in (
            (self.up, s.up_delay_ms, s.up_jitter_ms),
            (self.down, s.down_delay_ms, s.down_jitter_ms),
        ):
            d.meter.finish(now - (delay + jitter) / 1e3 - 0.2)

    def _report(self, now: float) -> None:
        self._close_seconds(now)
        parts = []
        for d in (self.up, self.down):
            recent = [x for x in d.meter.closed if x.second >= d.reported_upto]
            if recent:
                d.reported_upto = recent[-1].second + 1
            busy = [x for x in recent if x.busy_fraction >= 0.99 and x.error is not None]
            if busy:
                achieved = sum(x.achieved_mbps for x in busy) / len(busy)
                trace = sum(x.trace_mbps for x in busy) / len(busy)
                worst = max(abs(x.error) for x in busy)  # type: ignore[arg-type]
                rate = (
                    f"{achieved:.2f}/{trace:.2f} Mbit/s over {len(busy)} busy s "
                    f"(worst {worst * 100:.1f}%)"
                )
            else:
                sent = sum(x.achieved_mbps for x in recent) / max(1, len(recent))
                rate = f"{sent:.2f} Mbit/s (queue not busy)"
            lat = d.added.as_dict()
            late = d.lateness.as_dict()
            parts.append(
                f"{d.name} {rate}, fwd {d.pipe.popped}, added p50 {lat.get('p50_ms', 0):.1f} ms, "
                f"shaper p95 {late.get('p95_ms', 0):.2f} ms"
            )
        self._say(f"link t={now:.0f}s: " + "; ".join(parts))

    def snapshot(self) -> dict[str, Any]:
        """Counters for the status responder and the exit summary."""
        return {
            "node": "link",
            "uptime_s": self.now(),
            "vehicles": len(self._clouds) if self._nat else None,
            "up": self.up.summary(),
            "down": self.down.summary(),
            "vehicle_endpoint": self.vehicle_ep.counters.as_dict(),
        }

    def summary(self) -> dict[str, Any]:
        self._close_seconds(self.now())
        out = self.snapshot()
        out["settings"] = json.loads(self.settings.model_dump_json())
        for d in (self.up, self.down):
            out[d.name]["seconds"] = {
                "columns": ["second", "achieved_mbps", "trace_mbps", "busy_fraction"],
                "rows": [
                    [
                        x.second,
                        round(x.achieved_mbps, 4),
                        round(x.trace_mbps, 4),
                        round(x.busy_fraction, 3),
                    ]
                    for x in list(d.meter.closed)[-SUMMARY_SECONDS:]
                ],
            }
        out["started_unix"] = self.wall_start
        return out

    def close(self) -> None:
        for side in self._clouds.values():
            side.endpoint.close()
        self._clouds.clear()
        while self._closers:
            self._closers.pop()()

    def _say(self, line: str) -> None:
        print(line, file=self._log, flush=True)
