"""The cloud node's driver: sockets, threads and the wall clock around the sans-IO parts.

- A receiver thread reads datagrams as they come and stamps their arrival (so the arrival feedback
  the vehicles estimate bandwidth from is not distorted by model compute), reassembles them per
  vehicle (:class:`common.wire.fragments.Reassembler`, each vehicle with its own memory bound) and
  queues complete frames (:class:`cloud.scheduler.FairQueue`). Probes are answered at once.
- The main thread takes frames round-robin, runs :class:`common.perception.pipeline.CloudPipeline` with the
  vehicle's BEV history, replies (:mod:`common.wire.reply`, fragmented like frames) to the address the
  frame came from (through the link shaper's NAT port) and publishes the CPM segments on PUB.
- Every datagram or frame that is not used is counted by reason and dropped; nothing from the
  network raises out of the loops. SIGINT/SIGTERM stop both threads; the summary is returned.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

from cloud.scheduler import FairQueue, Job
from cloud.settings import CloudSettings
from common.codec.frame import peek_vehicle_id
from common.net.transport import CpmPublisher, open_endpoint
from common.wire.fragments import (
    DatagramError,
    Fragmenter,
    FrameComplete,
    FrameLost,
    Reassembler,
    ReassemblerConfig,
    parse_datagram,
)
from common.wire.reply import (
    Arrival,
    Reply,
    ReplyError,
    ReplyStatus,
    decode_probe,
    encode_reply,
    message_kind,
)

log = logging.getLogger("bevsplit.cloud")

RECV_WAIT_S = 0.02  # the receiver wakes at least this often (expiry, stop)
WORK_WAIT_S = 0.02  # the worker waits at most this long for a frame (status, stop)


@dataclass
class VehicleStats:
    frames: int = 0  # reassembled frames queued
    processed: int = 0  # CPM produced and replied
    probes: int = 0
    errors: dict[str, int] = field(default_factory=dict)  # reply status -> count
    bytes: int = 0
    cloud_ms_total: float = 0.0

    def count(self, status: ReplyStatus) -> None:
        k = status.name.lower()
        self.errors[k] = self.errors.get(k, 0) + 1


class VehicleState:
    """What the cloud keeps per vehicle."""

    def __init__(self, vehicle_id: int, settings: CloudSettings, now: float) -> None:
        from common.perception.model import BEVHistory

        self.vehicle_id = vehicle_id
        mb = 1 << 20
        frame_bytes = int(settings.max_frame_mb * mb)
        self.reassembler = Reassembler(
            ReassemblerConfig(
                frame_timeout=settings.frame_timeout_s,
                max_frame_age=max(5.0, settings.frame_timeout_s),
                max_frames_in_flight=8,
                max_frame_bytes=frame_bytes,
                max_total_bytes=max(frame_bytes, int(settings.vehicle_buffer_mb * mb)),
                remember_closed=1024,
            )
        )
        self.fragmenter = Fragmenter(vehicle_id, settings.datagram_size)
        self.history = BEVHistory()
        self.addr: Any = None
        self.first_seen = now
        self.last_seen = now
        self.stats = VehicleStats()


class CloudServer:
    def __init__(
        self,
        settings: CloudSettings,
        *,
        model: Any = None,
        clock: Callable[[], float] = time.time,
        out: TextIO | None = None,
    ) -> None:
        import torch

        from common.codec.frame import FrameDecoder
        from common.perception.model import build_model
        from common.perception.pipeline import CloudPipeline, allowed_shapes

        self.settings = settings
        self.clock = clock
        self.out = out if out is not None else sys.stderr
        torch.set_num_threads(settings.threads)
        self.model = (
            model if model is not None else build_model(settings.model, settings.checkpoint)
        )
        decoder = FrameDecoder(allowed_shapes(self.model), hmac_keys=settings.load_hmac_keys())
        self.pipeline = CloudPipeline(self.model, decoder, cpm_max_bytes=settings.cpm_max_bytes)
        self.endpoint = open_endpoint(settings.listen, settings.reply_to)
        self.publisher = CpmPublisher(settings.pub) if settings.pub else None
        self.status = None
        if settings.status:
            from common.net.status import StatusResponder

            self.status = StatusResponder(settings.status, self.status_report)
        self.queue = FairQueue(settings.queue_depth, settings.max_wait_ms / 1e3)
        self.vehicles: dict[int, VehicleState] = {}
        self.drops: dict[str, int] = {}  # datagrams and messages not used, by reason
        self.forgotten: dict[str, int] = {"vehicles": 0}
        self.replies_sent = 0
        self.processed = 0
        self.reply_datagrams_failed = 0
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._started = clock()
        self._receiver: threading.Thread | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def local_url(self) -> str | None:
        return self.endpoint.local_url

    def stop(self) -> None:
        self._stop.set()

    def warmup(self) -> None:
        """Run one synthetic frame through the cloud part and the CPM encoder, so that the first
        vehicle's first frame does not pay for lazy initialisation (the ASN.1 compiler, kernels)."""
        from common.perception.model import BEVHistory
        from common.perception.pipeline import VehiclePipeline

        vp = VehiclePipeline(self.model, vehicle_id=0)
        try:
            frame = vp.process(self.model.example_inputs(), 1, "fp32", seq=0, capture_time=1.2e9)
        finally:
            vp.close()
        key = self.pipeline.decoder.hmac_keys
        if key is None:  # an HMAC-only decoder would refuse the CRC frame; skip the decode then
            self.pipeline.process(frame.frame.data, history=BEVHistory())
        else:
            self.model.run_cloud(frame.features, self.model.example_inputs().meta, 1)

    def install_signal_handlers(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())

    def run(self) -> dict[str, Any]:
        """Serve until stopped (or ``duration_s``); returns the summary."""
        s = self.settings
        # The receiver thread stamps arrival times: let it run soon after a datagram comes even
        # while the main thread is in Python code (the default switch interval is 5 ms).
        sys.setswitchinterval(0.001)
        self._receiver = threading.Thread(target=self._receive_loop, name="cloud-recv", daemon=True)
        self._receiver.start()
        self._log(
            f"cloud: serving {s.model} on {self.local_url}"
            + (f", CPMs on {s.pub}" if s.pub else "")
        )
        end = None if s.duration_s is None else self._started + s.duration_s
        try:
            while not self._stop.is_set():
                if end is not None and self.clock() >= end:
                    break
                if self.status is not None:
                    self.status.handle(0.0)
                self._work_once()
        finally:
            self._stop.set()
            if self._receiver is not None:
                self._receiver.join(timeout=2.0)
            summary = self.status_report()
            self.close()
        return summary

    def close(self) -> None:
        for closer in (self.endpoint.close, self.pipeline.close):
            with contextlib.suppress(Exception):  # closing must not mask the run's result
                closer()
        if self.publisher is not None:
            self.publisher.close()
        if self.status is not None:
            self.status.close()

    def _log(self, msg: str) -> None:
        print(msg, file=self.out, flush=True)

    # -- receiving (receiver thread) -----------------------------------------------------------
    def _drop(self, reason: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1

    def _receive_loop(self) -> None:
        next_expiry = 0.0
        while not self._stop.is_set():
            try:
                got = self.endpoint.recv(timeout=RECV_WAIT_S)
            except Exception as exc:  # a transport failure must not end the node
                log.warning("receive failed: %s", exc)
                got = None
            now = self.clock()
            replies: list[tuple[VehicleState, Reply, Any]] = []
            with self._lock:
                if got is not None:
                    data, addr = got
                    try:
                        replies.extend(self._on_datagram(data, addr, now))
                    except Exception as exc:  # defence in depth: count, never crash
                        log.exception("datagram handling failed")
                        self._drop(f"internal:{type(exc).__name__}")
                if now >= next_expiry:
                    replies.extend(self._expire(now))
                    next_expiry = now + RECV_WAIT_S
            for state, reply, addr in replies:
                self._send_reply(state, reply, addr)

    def _vehicle(self, vid: int, now: float) -> VehicleState | None:
        state = self.vehicles.get(vid)
        if state is not None:
            return state
        if len(self.vehicles) >= self.settings.max_vehicles:
            idle = min(self.vehicles.values(), key=lambda v: v.last_seen)
            if now - idle.last_seen < self.settings.vehicle_idle_s:
                return None
            self._forget(idle.vehicle_id)
        state = VehicleState(vid, self.settings, now)
        self.vehicles[vid] = state
        return state

    def _forget(self, vid: int) -> None:
        self.vehicles.pop(vid, None)
        self.queue.remove(vid)
        self.forgotten["vehicles"] += 1

    def _on_datagram(
        self, data: bytes, addr: Any, now: float
    ) -> list[tuple[VehicleState, Reply, Any]]:
        try:
            d = parse_datagram(data)
        except DatagramError as exc:
            self._drop(f"datagram:{exc.reason.value}")
            return []
        keys = self.pipeline.decoder.hmac_keys
        if keys is not None and d.vehicle_id not in keys:  # no key: its frames cannot verify
            self._drop("unknown_vehicle")
            return []
        state = self._vehicle(d.vehicle_id, now)
        if state is None:
            self._drop("too_many_vehicles")
            return []
        state.last_seen = now
        state.addr = addr
        out = []
        events = state.reassembler.receive(data, now)
        for ev in events:
            if isinstance(ev, FrameComplete):
                out.extend(self._on_message(state, ev, addr, now))
            elif isinstance(ev, FrameLost):
                out.append(self._lost_reply(state, ev, addr, now))
        return out

    def _expire(self, now: float) -> list[tuple[VehicleState, Reply, Any]]:
        out = []
        for state in list(self.vehicles.values()):
            for ev in state.reassembler.poll(now):
                out.append(self._lost_reply(state, ev, state.addr, now))
        return out

    def _lost_reply(self, state: VehicleState, ev: FrameLost, addr: Any, now: float):
        state.stats.count(ReplyStatus.INCOMPLETE)
        arrival = None
        if ev.received >= 1:  # the fragments that came still measure the link
            per = -(-ev.frame_len // ev.fragments)
            nbytes = min(ev.frame_len, per * ev.received)
            arrival = Arrival(ev.first_arrival, ev.last_arrival, nbytes, ev.received)
        reply = Reply(
            "frame", state.vehicle_id, ev.seq, ReplyStatus.INCOMPLETE,
            f"{ev.missing} of {ev.fragments} fragments missing ({ev.reason.value})",
            arrival=arrival, sent=now,
        )  # fmt: skip
        return (state, reply, addr)

    def _on_message(self, state: VehicleState, ev: FrameComplete, addr: Any, now: float):
        kind = message_kind(ev.data)
        vid = state.vehicle_id
        if kind == "probe":
            try:
                probe = decode_probe(ev.data)
            except ReplyError as exc:
                self._drop(f"probe:{exc.reason}")
                return []
            if probe.vehicle_id != vid or probe.seq != ev.seq:
                self._drop("probe:mismatch")
                return []
            state.stats.probes += 1
            return [(state, Reply("pong", vid, ev.seq, sent=now), addr)]
        if kind != "frame":
            self._drop(f"message:{kind}")
            return []
        state.stats.frames += 1
        state.stats.bytes += len(ev.data)
        job = Job(vid, ev.seq, ev.data, ev.first_arrival, ev.last_arrival, ev.fragments, addr)
        out = []
        for old in self.queue.push(job):
            state.stats.count(ReplyStatus.SUPERSEDED)
            out.append(
                (
                    state,
                    self._error(old, ReplyStatus.SUPERSEDED, "a newer frame came", now),
                    old.addr,
                )
            )
        self._work.notify()
        return out

    # -- processing (main thread) ---------------------------------------------------------------
    @staticmethod
    def _arrival(job: Job) -> Arrival:
        return Arrival(job.first_arrival, job.last_arrival, len(job.data), job.fragments)

    def _error(self, job: Job, status: ReplyStatus, why: str, now: float, **kw: Any) -> Reply:
        return Reply(
            "frame", job.vehicle_id, job.seq, status, why[:200], arrival=self._arrival(job),
            queued_ms=max(0.0, (now - job.last_arrival) * 1e3), sent=now, **kw,
        )  # fmt: skip

    def _work_once(self) -> None:
        with self._lock:
            now = self.clock()
            job, stale = self.queue.pop(now)
            if job is None and not stale:
                self._work.wait(WORK_WAIT_S)
                job, stale = self.queue.pop(self.clock())
            states = {j.vehicle_id: self.vehicles.get(j.vehicle_id) for j in [*stale, job] if j}
        for j in stale:
            st = states.get(j.vehicle_id)
            if st is not None:
                st.stats.count(ReplyStatus.STALE)
                self._send_reply(
                    st, self._error(j, ReplyStatus.STALE, "waited too long", self.clock()), j.addr
                )
        if job is not None:
            st = states.get(job.vehicle_id)
            if st is not None:
                self._process(st, job)

    def _process(self, state: VehicleState, job: Job) -> None:
        from common.codec.frame import FrameDecodeError

        start = self.clock()
        queued_ms = max(0.0, (start - job.last_arrival) * 1e3)
        vid = peek_vehicle_id(job.data)
        if vid is not None and vid != job.vehicle_id:
            self._fail(state, job, ReplyStatus.BAD_FRAME, "frame:vehicle_mismatch",
                       "the frame's vehicle id differs from its datagrams'")  # fmt: skip
            return
        try:
            result = self.pipeline.process(job.data, history=state.history)
        except FrameDecodeError as exc:
            self._fail(state, job, ReplyStatus.BAD_FRAME, f"frame:{exc.reason}", str(exc))
            return
        except ValueError as exc:  # FrameMetaError, ModelInputError, CPM encoding
            self._fail(
                state, job, ReplyStatus.BAD_CONTENT, f"content:{type(exc).__name__}", str(exc)
            )
            return
        except Exception as exc:  # never let one frame take the node down
            log.exception("processing frame %s/%s failed", job.vehicle_id, job.seq)
            self._fail(state, job, ReplyStatus.INTERNAL, f"internal:{type(exc).__name__}", str(exc))
            return
        if result.header.seq != job.seq:
            self._fail(state, job, ReplyStatus.BAD_FRAME, "frame:seq_mismatch",
                       "the frame's sequence number differs from its datagrams'")  # fmt: skip
            return
        now = self.clock()
        reply = Reply(
            "frame", job.vehicle_id, job.seq, ReplyStatus.OK, "", tuple(result.cpm),
            len(result.detections), self._arrival(job), dict(result.timings), queued_ms, now,
        )  # fmt: skip
        with self._lock:
            state.stats.processed += 1
            self.processed += 1
            state.stats.cloud_ms_total += result.cloud_ms
        self._send_reply(state, reply, job.addr)
        if self.publisher is not None:
            for seg in result.cpm:
                self.publisher.publish(job.vehicle_id, seg)

    def _fail(
        self, state: VehicleState, job: Job, status: ReplyStatus, reason: str, why: str
    ) -> None:
        with self._lock:
            self._drop(reason)
            state.stats.count(status)
        self._send_reply(state, self._error(job, status, why, self.clock()), job.addr)

    def _send_reply(self, state: VehicleState, reply: Reply, addr: Any) -> None:
        dest = None if self.settings.reply_to else addr
        if dest is None and not self.settings.reply_to:
            return  # no address known for this vehicle
        try:
            data = encode_reply(reply)
        except ValueError as exc:  # e.g. too many CPM segments: say so instead of the CPM
            log.warning("reply %s/%s not encodable: %s", reply.vehicle_id, reply.seq, exc)
            data = encode_reply(Reply("frame", reply.vehicle_id, reply.seq, ReplyStatus.INTERNAL,
                                      str(exc)[:200], arrival=reply.arrival, sent=reply.sent))  # fmt: skip
        with self._send_lock:
            for dgram in state.fragmenter.iter_fragments(data, reply.seq):
                if not self.endpoint.send(dgram, dest):
                    self.reply_datagrams_failed += 1
            self.replies_sent += 1

    # -- status --------------------------------------------------------------------------------
    def status_report(self) -> dict[str, Any]:
        with self._lock:
            vehicles = {}
            reassembly: dict[str, int] = {}
            for vid, v in self.vehicles.items():
                rs = v.reassembler.stats
                for k, n in rs.drops.items():
                    reassembly[k] = reassembly.get(k, 0) + n
                vehicles[str(vid)] = {
                    "frames": v.stats.frames,
                    "processed": v.stats.processed,
                    "probes": v.stats.probes,
                    "errors": dict(v.stats.errors),
                    "bytes": v.stats.bytes,
                    "mean_cloud_ms": v.stats.cloud_ms_total / v.stats.processed
                    if v.stats.processed
                    else None,
                    "waiting": self.queue.waiting(vid),
                    "reassembly": {
                        "datagrams": rs.datagrams,
                        "completed": rs.frames_completed,
                        "lost": dict(rs.frames_lost),
                        "drops": dict(rs.drops),
                        "peak_bytes_in_flight": rs.peak_bytes_in_flight,
                    },
                }
            return {
                "node": "cloud",
                "model": self.settings.model,
                "uptime_s": self.clock() - self._started,
                "listen": self.local_url,
                "vehicles": vehicles,
                "drops": dict(self.drops),
                "reassembly_drops": reassembly,
                "forgotten_vehicles": self.forgotten["vehicles"],
                "processed": self.processed,
                "replies_sent": self.replies_sent,
                "reply_datagrams_failed": self.reply_datagrams_failed,
                "queued": len(self.queue),
                "cpm_published": self.publisher.published if self.publisher else 0,
                "endpoint": self.endpoint.counters.as_dict(),
            }


def summary_json(summary: dict[str, Any]) -> str:
    return json.dumps(summary, indent=2, default=str)
