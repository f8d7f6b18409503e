"""The vehicle node's driver: sockets, the clock, the model and the frame source around
:class:`vehicle.protocol.VehicleProtocol`, which holds every rule of the link (fragments, pacing,
replies, deadlines, the period, fallback).

The loop sleeps until the protocol's timer or the next datagram, whichever comes first; sends what
:meth:`~vehicle.protocol.VehicleProtocol.datagrams_to_send` releases; and answers each
:class:`~vehicle.events.ComputeFrame` by capturing the next synthetic six-camera scene (or
nuScenes sample) and running the vehicle part of the model
(:class:`common.perception.pipeline.VehiclePipeline`) or, onboard, the whole model, through its
compute engine (``--engine``: :mod:`common.compute`): ``torch`` runs the model; ``emulated`` builds
no model, draws the stage times from the profile, and the driver waits out what is left of them
(an ``Event`` wait, which does not spin a core) before it hands the frame over. A receiver
thread stamps each datagram's arrival so that measured latencies do not depend on what the main
thread was busy with. Each frame ends as one telemetry line; the summary is written at exit. The
node's output stream (stderr) shows the run's progress (:mod:`common.reports.progress`): a
rewritten status line on a terminal, a plain line every 5 s otherwise or when ``CI`` is set.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import torch

from common.cli.key_settings import INSECURE_WARNING
from common.net.status import StatusResponder
from common.net.transport import open_endpoint
from common.perception.cpm import cpm_spec
from common.reports.progress import ProgressPrinter, live_output
from vehicle.checks import check_against_model, check_static_in_profile
from vehicle.engines import estimator_for, make_engine, make_truth
from vehicle.events import ComputeFrame, FallbackEntered, FallbackLeft, FrameEnded
from vehicle.protocol import VehicleProtocol, VehicleProtocolConfig
from vehicle.records import RunRecords
from vehicle.settings import VehicleSettings
from vehicle.sources import resolve_profile, vehicle_key
from vehicle.summary import protocol_status

log = logging.getLogger("bevsplit.vehicle")

RX_QUEUE = 100_000  # datagrams buffered between the receiver thread and the loop
MAX_WAIT_S = 0.05  # the loop wakes at least this often (status requests, stop)
PREPARE_IDLE_S = 0.005  # prepare the next inputs when nothing is due for this long
#: Said once at start when the node runs without a key.
NO_KEY_WARNING = f"vehicle: {INSECURE_WARNING}, this one included."


class VehicleNode:
    def __init__(
        self,
        settings: VehicleSettings,
        *,
        model: Any = None,
        clock: Callable[[], float] = time.time,
        out: TextIO | None = None,
    ) -> None:
        self.settings = s = settings
        self.clock = clock
        self.out = out if out is not None else sys.stderr
        torch.set_num_threads(s.threads)
        self.profile = resolve_profile(s.profile, self._log, s.model, s.engine)
        if s.engine != "emulated":
            # The profile is checked against the model before the model is built (one clear
            # line); the emulated engine has no model (the profile is its compute).
            check_against_model(s, self.profile, model.config if model is not None else None)
        else:
            check_static_in_profile(s, self.profile)
        self.t0 = clock()
        # The trace's time axis starts with the link (trace_t0), else with our loop (run()).
        self._trace_t0 = s.trace_t0 if s.trace_t0 is not None else self.t0
        self._truth = make_truth(s, lambda: self._trace_t0)
        estimator = estimator_for(s, self._truth)
        key = vehicle_key(s)
        s.out.mkdir(parents=True, exist_ok=True)
        self.engine, self.accuracy = make_engine(s, self.profile, model, key, clock, self._log)
        self.endpoint = open_endpoint(s.listen, s.cloud)
        # Sequence numbers never repeat across restarts: they start at the start time in us (the
        # cloud's replay window then moves up to them). Replies count only from the address
        # datagrams go to (None with zmq+udp://: no source addresses).
        cfg = VehicleProtocolConfig.from_settings(
            s, first_seq=int(self.t0 * 1e6), key=key, peer=self.endpoint.peer_address
        )
        self.protocol = VehicleProtocol(cfg, self.profile, estimator)
        self.status = StatusResponder(s.status, self.status_report) if s.status else None
        self._rx: queue.Queue[tuple[bytes, Any, float]] = queue.Queue(RX_QUEUE)
        self.rx_overflow = 0
        self.send_failed = 0
        self._stop = threading.Event()
        self.records = RunRecords(s, self.engine, self.accuracy, self._truth, self._log)
        self.progress = self.records.progress
        self._printer = ProgressPrinter(self.out, live_output(self.out))
        if key is None:  # said once the node is up: a start-up error stays one line
            self._log(NO_KEY_WARNING)

    def _log(self, msg: str) -> None:
        print(msg, file=self.out, flush=True)

    # -- lifecycle -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def warmup(self) -> None:
        """Warm the engine up and load the CPM decoder, so the first cycle is typical."""
        self.engine.warmup()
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
                self._rx.put_nowait((got[0], got[1], self.clock()))
            except queue.Full:
                self.rx_overflow += 1

    def run(self) -> dict[str, Any]:
        s, p = self.settings, self.protocol
        sys.setswitchinterval(0.001)  # see cloud.server: arrival stamps of the receiver thread
        rx = threading.Thread(target=self._receive_loop, name="vehicle-recv", daemon=True)
        rx.start()
        mode = (
            f"static {s.split},{s.precision}" if s.mode == "static" else f"adaptive ({s.estimator})"
        )
        self._log(
            f"vehicle {s.vehicle_id}: {mode}, period {s.period_ms:g} ms, lat_max {s.lat_max_ms:g} ms,"
            f" profile {self.profile.name}, engine {self._engine_text()}, to {s.cloud}"
        )
        start = self.clock()
        if s.trace_t0 is None:
            self._trace_t0 = start
        self.engine.prepare()
        p.start(start)
        self.progress.start = start
        try:
            while not self._stop.is_set() and not p.done:
                p.handle_timer(self.clock())
                self._send()
                self._handle_events()
                self._wait()
                self._printer.show(self.progress.snapshot(self.clock()), time.monotonic())
        finally:
            p.close(self.clock())
            self._handle_events(compute=False)
            self._printer.show(self.progress.snapshot(self.clock()), time.monotonic(), force=True)
            self._printer.close()
            self._stop.set()
            rx.join(timeout=2.0)
            summary = self._summary()
            self._close()
        return summary

    def _close(self) -> None:
        for closer in [self.endpoint.close, self.engine.close, *self.records.closers()]:
            with contextlib.suppress(Exception):
                closer()
        if self.status is not None:
            self.status.close()

    # -- the loop's steps ----------------------------------------------------------------------
    def _send(self) -> None:
        for data, _peer in self.protocol.datagrams_to_send(self.clock()):  # the endpoint's peer
            if not self.endpoint.send(data):
                self.send_failed += 1

    def _handle_events(self, compute: bool = True) -> None:
        vid = self.settings.vehicle_id
        while (ev := self.protocol.next_event()) is not None:
            match ev:
                case ComputeFrame() if compute:
                    self._compute(ev)
                    self._send()  # the frame's first datagrams leave at once
                case FrameEnded(result=r):
                    self.records.add(r)
                case FallbackEntered(silent_cycles=n):
                    self._log(
                        f"vehicle {vid}: cloud silent for {n} cycles: falling back to onboard"
                    )
                case FallbackLeft():
                    self._log(f"vehicle {vid}: the cloud answers again: back to hybrid")
                # ReplyDropped: counted by the protocol (status_report's bad_replies)

    def _wait(self) -> None:
        """Hand over datagrams until the protocol's timer (at most MAX_WAIT_S)."""
        p = self.protocol
        if self.status is not None:
            self.status.handle(0.0)
        timer, now = p.get_timer(), self.clock()
        wait = MAX_WAIT_S if timer is None else min(max(timer - now, 0.0), MAX_WAIT_S)
        if wait >= PREPARE_IDLE_S and self.engine.prepare():
            return  # the next inputs were prepared while the reply is on its way
        try:
            data, src, t = self._rx.get(timeout=wait) if wait > 0 else self._rx.get_nowait()
        except queue.Empty:
            return
        p.receive_datagram(data, src, t)
        for _ in range(1000):  # what else came meanwhile, without waiting
            try:
                data, src, t = self._rx.get_nowait()
            except queue.Empty:
                return
            p.receive_datagram(data, src, t)

    def _compute(self, ev: ComputeFrame) -> None:
        p = self.protocol
        started = time.perf_counter()
        try:
            if ev.onboard:
                out = self.engine.onboard(
                    seq=ev.seq, precision=ev.precision, capture_time=ev.capture_time
                )
            else:
                assert ev.split is not None and ev.precision is not None
                res = self.engine.encode(
                    seq=ev.seq, split=ev.split, precision=ev.precision,
                    capture_time=ev.capture_time, send_time=self.clock(),
                )  # fmt: skip
        except Exception as exc:  # the engine refusing an input is this frame's loss only
            log.exception("vehicle compute failed")
            kind = "onboard_error" if ev.onboard else "encode_error"
            p.compute_failed(ev.seq, f"{kind}:{type(exc).__name__}", self.clock())
            return
        # An emulated engine's work takes the time it drew: wait out what is left of it.
        self._wait_out(started, out.duration_s if ev.onboard else res.duration_s)
        if ev.onboard:
            p.onboard_done(ev.seq, out.timings, out.objects, out.cpm, self.clock())
        else:
            p.frame_encoded(ev.seq, res.frame, res.timings, self.clock())

    def _wait_out(self, started: float, duration_s: float) -> None:
        """Block (without spinning) until ``duration_s`` after ``started`` (perf_counter); a
        measured engine's duration has passed already."""
        left = duration_s - (time.perf_counter() - started)
        if left > 0:
            self._stop.wait(left)

    def _engine_text(self) -> str:
        d = self.engine.describe()
        return f"{d['name']} ({d.get('model') or d.get('profile')})"

    def status_report(self) -> dict[str, Any]:
        return {
            "node": "vehicle",
            "engine": self.engine.name,
            "vehicle_id": self.settings.vehicle_id,
            **protocol_status(self.protocol, self.clock()),
            "send_failed": self.send_failed,
            "rx_overflow": self.rx_overflow,
            "endpoint": self.endpoint.counters.as_dict(),
        }

    def _summary(self) -> dict[str, Any]:
        estimates = self.protocol.controller.estimates
        return self.records.write_summary(self.profile, self.status_report(), estimates)
