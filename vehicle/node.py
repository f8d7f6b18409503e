"""The vehicle node's driver: sockets, the clock, the model and the frame source around
:class:`vehicle.controller.VehicleController`.

Every period: the controller decides (static or adaptive, or onboard in fallback); the frame is
captured (the next synthetic six-camera scene, or nuScenes sample); then either the whole model
runs onboard, or :class:`common.perception.pipeline.VehiclePipeline` runs the vehicle part and its frame goes
out in datagrams. Between cycles the loop hands replies to the controller as they come and expires
deadlines. A receiver thread stamps each datagram's arrival time so that measured latencies do not
depend on what the main thread was busy with. Each frame ends as one telemetry line; the summary
is written at exit.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

from common.net.transport import open_endpoint
from common.wire.fragments import Fragmenter, FrameComplete, Reassembler, ReassemblerConfig
from common.wire.reply import MAX_REPLY_BYTES, Probe, ReplyError, decode_reply, encode_probe
from vehicle.controller import ControllerConfig, FrameResult, VehicleController
from vehicle.settings import DEFAULT_PROFILE, FALLBACK_PROFILE, VehicleSettings
from vehicle.summary import summarize

log = logging.getLogger("bevsplit.vehicle")

RX_QUEUE = 100_000  # datagrams buffered between the receiver thread and the loop
PACING_CHUNK_BYTES = 64 << 10  # the pacer sleeps at most once per this many bytes sent


def resolve_profile(name: str | None, warn: Callable[[str], None]) -> Any:
    """The profile to use: ``name``, else the shipped nano profile, else the paper's (warning)."""
    from common.adaptation.profile import builtin_names, load_profile

    if name is not None:
        return load_profile(name)
    if DEFAULT_PROFILE in builtin_names():
        return load_profile(DEFAULT_PROFILE)
    warn(
        f"vehicle: no {DEFAULT_PROFILE} profile is shipped yet; using the paper's table "
        f"({FALLBACK_PROFILE}), whose numbers are not this machine's (online correction applies)"
    )
    return load_profile(FALLBACK_PROFILE)


def synthetic_frames(model: Any, seed: int, scene: str) -> Iterator[Any]:
    """Endless synthetic six-camera scenes: new images and pose every frame (``seed + i``)."""
    i = 0
    while True:
        inputs = model.example_inputs(seed=seed + i)
        yield replace(inputs, meta=replace(inputs.meta, scene_token=scene))
        i += 1


class VehicleNode:
    def __init__(
        self,
        settings: VehicleSettings,
        *,
        model: Any = None,
        clock: Callable[[], float] = time.time,
        out: TextIO | None = None,
    ) -> None:
        import torch

        from common.adaptation.bandwidth import make_estimator
        from common.perception.model import BEVHistory, build_model
        from common.perception.pipeline import VehiclePipeline

        self.settings = s = settings
        self.clock = clock
        self.out = out if out is not None else sys.stderr
        torch.set_num_threads(s.threads)
        self.model = model if model is not None else build_model(s.model, s.checkpoint)
        self.profile = resolve_profile(s.profile, self._log)
        self.t0 = clock()
        self._truth = self._load_truth()
        estimator = make_estimator(
            s.estimator,
            truth=(lambda now: self._truth(now)) if self._truth else None,  # type: ignore[misc]
            **({} if s.estimator == "oracle" else {"prior": s.prior_mbps}),
        )
        cfg = ControllerConfig(
            period_s=s.period_ms / 1e3,
            lat_max_ms=s.lat_max_ms,
            mode=s.mode,
            split=s.split,
            precision=s.precision,
            fallback_after=s.fallback_after,
            max_backoff=s.max_backoff,
            correction_alpha=s.correction_alpha if s.correct else 0.0,
        )
        # Sequence numbers never repeat across restarts (see common.wire.fragments).
        self.controller = VehicleController(
            cfg, self.profile, estimator, first_seq=int(self.t0 * 1e6)
        )
        key = bytes.fromhex(s.hmac_key) if s.hmac_key else None
        self.pipeline = VehiclePipeline(
            self.model, vehicle_id=s.vehicle_id, hmac_key=key, clock=clock
        )
        self.fragmenter = Fragmenter(s.vehicle_id, s.datagram_size)
        self.reassembler = Reassembler(
            ReassemblerConfig(
                frame_timeout=1.0,
                max_frame_age=5.0,
                max_frames_in_flight=16,
                max_frame_bytes=MAX_REPLY_BYTES,
                max_total_bytes=8 * MAX_REPLY_BYTES,
            )
        )
        self.history = BEVHistory()  # for onboard runs
        self.endpoint = open_endpoint(s.listen, s.cloud)
        self.status = None
        if s.status:
            from common.net.status import StatusResponder

            self.status = StatusResponder(s.status, self.status_report)
        self.source = self._source()
        self._rx: queue.Queue[tuple[bytes, float]] = queue.Queue(RX_QUEUE)
        self.rx_overflow = 0
        self.bad_replies: dict[str, int] = {}
        self.overruns = 0  # cycles skipped because the previous one ran past its slot
        self.send_failed = 0
        self._stop = threading.Event()
        s.out.mkdir(parents=True, exist_ok=True)
        self._telemetry = (s.out / "telemetry.jsonl").open("w")

    # -- setup helpers -------------------------------------------------------------------------
    def _log(self, msg: str) -> None:
        print(msg, file=self.out, flush=True)

    def _load_truth(self) -> Callable[[float], float] | None:
        s = self.settings
        if s.trace is None:
            return None
        from common.adaptation.traces import load_trace
        from common.wire.link_model import RateSchedule

        trace = load_trace(s.trace, format=s.trace_format, column=s.trace_column)
        sched = RateSchedule.from_trace(trace, budget=s.budget, loop=s.trace_loop)
        self._trace_t0 = s.trace_t0 if s.trace_t0 is not None else self.t0
        return lambda now: float(sched.rate_at(max(0.0, now - self._trace_t0))) / 1e6

    def _source(self) -> Iterator[Any]:
        s = self.settings
        if s.dataroot is None:
            return synthetic_frames(self.model, s.seed, f"synthetic-vehicle-{s.vehicle_id}")
        from common.datasets.nuscenes import NuScenesSource

        src = NuScenesSource(s.dataroot, s.nuscenes_version, self.model.config)

        def frames() -> Iterator[Any]:
            while True:
                for f in src:
                    yield f.inputs

        return frames()

    # -- lifecycle -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def warmup(self) -> None:
        """Run the vehicle part once and load the CPM decoder, so the first cycle is typical."""
        from common.perception.cpm.spec import cpm_spec

        inputs = self.model.example_inputs(seed=self.settings.seed + 10_000)
        self.pipeline.process(inputs, 1, "fp32", seq=0, capture_time=1.2e9)
        if self.settings.decode_cpm:
            cpm_spec()

    def install_signal_handlers(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                got = self.endpoint.recv(timeout=0.02)
            except Exception as exc:  # a transport failure must not end the node
                log.warning("receive failed: %s", exc)
                continue
            if got is None:
                continue
            try:
                self._rx.put_nowait((got[0], self.clock()))
            except queue.Full:
                self.rx_overflow += 1

    def run(self) -> dict[str, Any]:
        s = self.settings
        ctl = self.controller
        period = s.period_ms / 1e3
        sys.setswitchinterval(0.001)  # see cloud.server: arrival stamps of the receiver thread
        rx = threading.Thread(target=self._receive_loop, name="vehicle-recv", daemon=True)
        rx.start()
        mode = (
            f"static {s.split},{s.precision}" if s.mode == "static" else f"adaptive ({s.estimator})"
        )
        self._log(
            f"vehicle {s.vehicle_id}: {mode}, period {s.period_ms:g} ms, lat_max {s.lat_max_ms:g} ms,"
            f" profile {self.profile.name}, model {s.model}, to {s.cloud}"
        )
        start = self.clock()
        if s.trace_t0 is None:
            self._trace_t0 = start  # the trace's time axis starts with the loop
        end = None if s.duration_s is None else start + s.duration_s
        slot = 0
        inputs = next(self.source)
        try:
            while not self._stop.is_set():
                if s.frames is not None and ctl.stats.cycles >= s.frames:
                    break
                due = start + slot * period
                if end is not None and due >= end:
                    break
                self._pump(until=due)
                if self._stop.is_set():
                    break
                self._cycle(inputs)
                inputs = next(self.source)  # prepared while the reply is on its way
                slot += 1
                behind = math.floor((self.clock() - start) / period) + 1
                if behind > slot:  # this cycle ran past the next slot(s): skip them
                    self.overruns += behind - slot
                    slot = behind
            # Wait for the replies still due (bounded by deadline + linger).
            limit = self.clock() + s.lat_max_ms / 1e3 + ctl.config.linger
            while ctl.next_deadline() is not None and self.clock() < limit:
                self._pump(until=min(limit, self.clock() + 0.05))
                if self._stop.is_set():
                    break
            for r in ctl.drain(self.clock()):
                self._emit(r)
        finally:
            self._stop.set()
            rx.join(timeout=2.0)
            summary = self._summary()
            self._close()
        return summary

    def _close(self) -> None:
        for closer in (self.endpoint.close, self.pipeline.close, self._telemetry.close):
            with contextlib.suppress(Exception):
                closer()
        if self.status is not None:
            self.status.close()

    # -- one cycle -----------------------------------------------------------------------------
    def _cycle(self, inputs: Any) -> None:
        from common.perception.pipeline import run_onboard

        ctl = self.controller
        s = self.settings
        now = self.clock()
        d = ctl.decide(now)
        for ev in ctl.events:
            self._log(f"vehicle {s.vehicle_id}: {ev}")
        ctl.events.clear()
        if d.probe_seq is not None:
            self._send(encode_probe(Probe(s.vehicle_id, d.probe_seq, now)), d.probe_seq)
        if (
            s.dataroot is None
        ):  # synthetic scenes take the capture time; dataset samples keep theirs
            inputs = replace(inputs, meta=replace(inputs.meta, timestamp=d.capture_time))
        if d.onboard:
            try:
                out = run_onboard(
                    self.model, inputs, station_id=s.vehicle_id, capture_time=d.capture_time,
                    history=self.history,
                )  # fmt: skip
            except Exception as exc:  # the model refusing an input is this frame's loss only
                log.exception("onboard run failed")
                self._emit(ctl.send_failed(d, self.clock(), f"onboard_error:{type(exc).__name__}"))
                return
            self._emit(
                ctl.onboard_done(
                    d, self.clock(), local=out.timings, objects=len(out.detections), cpm=out.cpm
                )
            )
            return
        try:
            vo = self.pipeline.process(
                inputs, d.split, d.precision, seq=d.seq, capture_time=d.capture_time
            )
        except Exception as exc:
            log.exception("vehicle pipeline failed")
            self._emit(ctl.send_failed(d, self.clock(), f"encode_error:{type(exc).__name__}"))
            return
        data = vo.frame.data
        started = self.clock()  # the round trip starts with the first datagram
        n = self._send(data, d.seq)
        ctl.sent(d, started, frame_bytes=len(data), fragments=n, local=vo.timings)

    def _send(self, data: bytes, seq: int) -> int:
        """Send a message's fragments, paced at ``send_rate_mbps`` (checked every 64 kB)."""
        rate = self.settings.send_rate_mbps * 1e6 / 8  # bytes/s
        start = time.perf_counter()
        n = sent = burst = 0
        for dgram in self.fragmenter.iter_fragments(data, seq):
            if not self.endpoint.send(dgram):
                self.send_failed += 1
            n += 1
            sent += len(dgram)
            burst += len(dgram)
            if rate > 0 and burst >= PACING_CHUNK_BYTES:
                burst = 0
                ahead = start + sent / rate - time.perf_counter()
                if ahead > 0:
                    time.sleep(ahead)
        return n

    # -- between cycles ------------------------------------------------------------------------
    def _pump(self, until: float) -> None:
        """Handle replies and deadlines until ``until`` (clock time)."""
        ctl = self.controller
        while not self._stop.is_set():
            now = self.clock()
            for r in ctl.poll(now):
                self._emit(r)
            for _ in self.reassembler.poll(now):
                pass  # an incomplete reply: its frame ends by its deadline
            if self.status is not None:
                self.status.handle(0.0)
            if now >= until:
                return
            wait = until - now
            nd = ctl.next_deadline()
            if nd is not None:
                wait = min(wait, max(0.0, nd - now))
            try:
                data, t = self._rx.get(timeout=min(max(wait, 0.0), 0.05))
            except queue.Empty:
                continue
            self._on_datagram(data, t)

    def _on_datagram(self, data: bytes, t: float) -> None:
        s = self.settings
        for ev in self.reassembler.receive(data, t):
            if not isinstance(ev, FrameComplete):
                continue
            try:
                reply = decode_reply(ev.data)
            except ReplyError as exc:
                self.bad_replies[exc.reason] = self.bad_replies.get(exc.reason, 0) + 1
                continue
            if reply.vehicle_id != s.vehicle_id or ev.vehicle_id != s.vehicle_id:
                self.bad_replies["other_vehicle"] = self.bad_replies.get("other_vehicle", 0) + 1
                continue
            result = self.controller.on_reply(reply, ev.last_arrival)
            for msg in self.controller.events:
                self._log(f"vehicle {s.vehicle_id}: {msg}")
            self.controller.events.clear()
            if result is not None:
                self._emit(result)

    # -- telemetry -----------------------------------------------------------------------------
    def _emit(self, r: FrameResult) -> None:
        s = self.settings
        rec = r.telemetry()
        rec["vehicle"] = s.vehicle_id
        rec["mode"] = "fallback" if r.fallback else "hybrid"
        rec["lat_max_ms"] = s.lat_max_ms
        rec["bw_true_mbps"] = self._truth(r.capture_time) if self._truth else None
        rec["cpm_objects"] = None
        rec["cpm_decoded"] = None
        if s.decode_cpm and r.cpm:
            rec["cpm_objects"], rec["cpm_decoded"] = self._count_objects(r.cpm)
        self._telemetry.write(json.dumps(rec) + "\n")
        self._telemetry.flush()

    @staticmethod
    def _count_objects(segments: tuple[bytes, ...]) -> tuple[int | None, bool]:
        from common.perception.cpm import decode_cpm

        total = 0
        try:
            for seg in segments:
                total += len(decode_cpm(seg).objects)
        except ValueError:
            return None, False
        return total, True

    def status_report(self) -> dict[str, Any]:
        st = self.controller.stats
        return {
            "node": "vehicle",
            "vehicle_id": self.settings.vehicle_id,
            "fallback": self.controller.fallback,
            "cycles": st.cycles,
            "frames": st.frames,
            "replies": st.replies,
            "pongs": st.pongs,
            "probes": st.probes,
            "late_replies": st.late_replies,
            "expired_replies": st.expired_replies,
            "unknown_replies": st.unknown_replies,
            "fallbacks": st.fallbacks,
            "recoveries": st.recoveries,
            "bw_samples": st.bw_samples,
            "backoffs": st.backoffs,
            "bw_estimate_mbps": self.controller.estimator.estimate(self.clock()),
            "overruns": self.overruns,
            "send_failed": self.send_failed,
            "rx_overflow": self.rx_overflow,
            "bad_replies": dict(self.bad_replies),
            "endpoint": self.endpoint.counters.as_dict(),
            "reply_reassembly": {
                "lost": dict(self.reassembler.stats.frames_lost),
                "drops": dict(self.reassembler.stats.drops),
            },
        }

    def _summary(self) -> dict[str, Any]:
        s = self.settings
        # The telemetry file is the record (flushed per frame); nothing grows in memory per frame.
        with (s.out / "telemetry.jsonl").open() as f:
            out = summarize((json.loads(line) for line in f if line.strip()), s.lat_max_ms)
        out["node"] = self.status_report()
        out["estimates"] = {
            str(k): {
                "local_ms": c.local_ms,
                "cloud_ms": c.cloud_ms,
                "downlink_ms": c.downlink_ms,
                "payload_bits": c.payload_bits,
                "samples": c.samples,
            }
            for k, c in self.controller.estimates.items()
        }
        out["settings"] = json.loads(s.model_dump_json())
        out["profile"] = self.profile.name
        path: Path = s.out / "summary.json"
        path.write_text(json.dumps(out, indent=2) + "\n")
        return out
