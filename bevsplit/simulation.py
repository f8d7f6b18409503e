"""``bevsplit simulate``: the live system as a discrete-event simulation on virtual time.

The same cores run as live: each vehicle is a :class:`vehicle.protocol.VehicleProtocol` with its
estimator and an :class:`~common.compute.emulated.EmulatedVehicleEngine`; the cloud is one
:class:`cloud.protocol.CloudProtocol` with ``workers`` compute slots and an
:class:`~common.compute.emulated.EmulatedCloudEngine`; between them, each vehicle has its own
uplink and downlink :class:`common.wire.link_model.LinkPipe` (the link shaper's model: trace x
budget, delay, jitter, loss, drop-tail queue), seeded per vehicle and direction. Every datagram is
signed with a per-vehicle key derived from the seed, so the cloud's and the vehicles' checks run as
they do live.

Time is virtual: a heap of timed events (a protocol's timer, a datagram's delivery, a compute's end
at the time the engine drew), no sockets and no sleeping. The clock the protocols see starts at
:data:`EPOCH` (a fixed UNIX time, so capture times and CPM timestamps are valid and the same in
every run); the links' axis starts at 0 with it, as the live link's trace starts with the run.

Output: the run folder of a live vehicle (``telemetry.jsonl`` in the vehicle node's record format,
``summary.json``, and the report and plots of :mod:`common.reports.run_report`), one folder per
vehicle (``vehicle-<id>/``) when there are several, and the top-level ``summary.json`` holding the
fleet's figures. Nothing in the files depends on the wall clock: the same settings and seed give the
same bytes.
"""

from __future__ import annotations

import gc
import hashlib
import heapq
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from bevsplit.demo import default_trace_scale
from bevsplit.simulation_settings import SimSettings
from cloud.allocator import AllocatorConfig
from cloud.events import ComputeFrame as CloudCompute
from cloud.events import VehicleAdmitted, VehicleForgotten
from cloud.protocol import CloudProtocol, CloudProtocolConfig, ComputeResult, FailureKind
from common.adaptation.bandwidth import make_estimator
from common.adaptation.cells import get_cell
from common.adaptation.profile import Profile, load_profile
from common.adaptation.traces import Trace, load_trace, rotated, synth_trace, write_csv
from common.codec.frame import FrameDecodeError, FrameDecoder
from common.codec.tag_memo import TagMemo
from common.compute.emulated import (
    CPM_TIME_BITS,
    EmulatedCloudEngine,
    EmulatedVehicleEngine,
    cpm_time_offset,
    emulated_limits,
)
from common.wire.cell import CellConfig, SharedCell
from common.wire.flow_cell import FLOW_SHARING_MODEL, FlowCell, TrainDelivery
from common.wire.fragments import FragmentRun
from common.wire.link_model import LinkConfig, LinkPipe, RateSchedule
from vehicle.checks import check_static_in_profile
from vehicle.controller import ControllerConfig
from vehicle.events import ComputeFrame, FrameEnded
from vehicle.protocol import VehicleProtocol, VehicleProtocolConfig
from vehicle.summary import (
    config_accuracies,
    count_cpm_objects,
    estimates_summary,
    merge_accuracy,
    protocol_status,
    summarize,
    telemetry_line,
)

#: The collector's first threshold during a run (allocations between two young collections).
_GC_THRESHOLD = 50_000

#: The virtual clock's start (UNIX seconds, 2027-01-15): the protocols' ``now`` at time 0.
EPOCH = 1_800_000_000.0


#: The sharing model of ``--cell shared`` (:mod:`common.wire.cell`), as the run's files state it.
SHARING_MODEL = (
    "per-vehicle drop-tail queues served round-robin, one datagram at a time, at the cell's "
    "rate (equal shares of the busy capacity, to within a datagram), uplink and downlink"
)


def cell_key(direction: str, k: int) -> str:
    """The key of cell ``k``'s ``direction`` ("up" or "down") in :attr:`Simulation.cells`."""
    return direction if k == 0 else f"{direction}/{k}"


def sim_key(seed: int, vehicle_id: int) -> bytes:
    """The pre-shared key of a simulated vehicle (derived: the same in every run of a seed)."""
    return hashlib.sha256(f"bevsplit-simulate:{seed}:{vehicle_id}".encode()).digest()


@dataclass
class _Vehicle:
    vid: int
    protocol: VehicleProtocol
    engine: EmulatedVehicleEngine
    up: LinkPipe[bytes] | None  # None: the vehicle is in the shared cell
    down: LinkPipe[bytes] | None
    telemetry: TextIO
    folder: Path
    timer: float | None = None  # the timer last scheduled


class Simulation:
    """One run: build with settings, :meth:`run` to the end, read :attr:`summary`."""

    def __init__(
        self,
        s: SimSettings,
        profile: Profile,
        uplink: RateSchedule | Sequence[RateSchedule],
        downlink: RateSchedule | None = None,
        *,
        engine_profile: Profile | None = None,
        lazy: bool = True,
    ) -> None:
        self.s = s
        # lazy: datagrams made only when the shared cell accepts them, frames tagged only when a
        # datagram reaches the tag; eager: every datagram and tag made (the reference the lazy
        # path is tested against: the same files, byte for byte).
        self.lazy = lazy
        self.profile = profile
        # What the emulated engines draw from (default: the controllers' profile); ``bevsplit
        # compare`` gives a torch run's measured stage times here.
        self.engine_profile = engine_profile if engine_profile is not None else profile
        # One uplink schedule per cell (--cells: each cell its own trace offset).
        self._up_schedules = [uplink] if isinstance(uplink, RateSchedule) else list(uplink)
        if len(self._up_schedules) != s.cells:
            raise ValueError(f"{s.cells} cells need as many uplinks, got {len(self._up_schedules)}")
        self._up_schedule = self._up_schedules[0]
        self._down_schedule = downlink or RateSchedule.fixed(s.down_mbps)
        #: With ``--cell shared``: the uplink and downlink cells, keyed "up" and "down" (the
        #: first cell), "up/k" and "down/k" (cell k of --cells).
        self.cells: dict[str, SharedCell[bytes] | FlowCell[bytes]] = {}
        self._cell_timers: dict[str, float | None] = {}
        per = -(-s.vehicles // s.cells)  # vehicles per cell (the last one may have fewer)
        #: Each vehicle's cell index.
        self.cell_of = {vid: (vid - 1) // per for vid in self._ids()}
        self._members = [sum(1 for k in self.cell_of.values() if k == c) for c in range(s.cells)]
        if s.cell == "shared":
            for k, sched in enumerate(self._up_schedules):
                self.cells[cell_key("up", k)] = self._cell(
                    sched, s.up_delay_ms, s.up_jitter_ms, s.loss
                )
                self.cells[cell_key("down", k)] = self._cell(
                    self._down_schedule, s.down_delay_ms, s.down_jitter_ms, s.down_loss
                )
        self._heap: list[tuple[float, int, str, Any]] = []
        self._order = itertools.count()
        self.now = EPOCH
        self._last_cycle = EPOCH + s.duration_s  # no vehicle is done before
        self._end = self._last_cycle + 10 * s.lat_max_ms / 1e3 + 5.0
        keys = {vid: sim_key(s.seed, vid) for vid in self._ids()}
        self.cloud = CloudProtocol(
            CloudProtocolConfig(
                max_vehicles=max(16, s.vehicles),
                queue_depth=s.queue_depth,
                max_wait_s=s.max_wait_ms / 1e3,
                compute_slots=s.workers,
                keys=keys,
                allocator=AllocatorConfig.from_rows(profile.active(), s.lat_max_ms, s.workers)
                if s.adaptation == "coordinated"
                else None,
            )
        )
        self._cloud_timer: float | None = None
        # The cloud's timer is asked for lazily (get_timer looks at every vehicle): after the
        # cloud changed ("dirty" since some time), no deadline of it can be sooner than the old
        # timer or that time plus the shortest of its timeouts, so the timer is asked then.
        c = self.cloud.config
        self._cloud_horizon = min(
            c.reassembly.frame_timeout, c.reassembly.max_frame_age, c.max_wait_s, c.vehicle_idle_s
        )
        self._cloud_dirty_since: float | None = None
        self._cpm_counts: dict[tuple[tuple[int, int], ...], tuple[int | None, bool]] = {}
        self._cpm_time_offset = cpm_time_offset()
        # The vehicles' frame tags, which the cloud's decoder would compute again over the same
        # bytes with the same key (common/codec/tag_memo.py); a frame is taken when verified, so
        # few wait (one entry a vehicle: every frame of 25- and 40-vehicle runs found its tag).
        self.tag_memo = TagMemo(capacity=max(16, s.vehicles))
        self.vehicles: dict[int, _Vehicle] = {}
        for vid in self._ids():
            self.vehicles[vid] = self._vehicle(vid, keys[vid])
        # The allowed shapes from the vehicles' frame sizes (the first engine's, shared by all).
        limits = emulated_limits(
            self.engine_profile, authenticated=True, sizer=self.vehicles[1].engine.frames
        )
        self.cloud_engine = EmulatedCloudEngine(
            self.engine_profile,
            FrameDecoder(limits, hmac_keys=keys, tag_memo=self.tag_memo),
            seed=s.seed,
            decode_tensors=False,  # verified and parsed; the zeros' values are read by no model
        )

    def _ids(self) -> range:
        return range(1, self.s.vehicles + 1)

    def _cell(self, sched: RateSchedule, delay_ms: float, jitter_ms: float, loss: float):
        model = FlowCell if self.s.cell_model == "flow" else SharedCell
        return model[bytes](
            CellConfig(
                schedule=sched,
                delay_s=delay_ms / 1e3,
                jitter_s=jitter_ms / 1e3,
                loss=loss,
                queue_limit_bytes=self.s.queue_bytes,
            )
        )

    def _link(self, sched: RateSchedule, delay_ms: float, jitter_ms: float, loss: float, seed):
        return LinkPipe(
            LinkConfig(
                schedule=sched,
                delay_s=delay_ms / 1e3,
                jitter_s=jitter_ms / 1e3,
                loss=loss,
                queue_limit_bytes=self.s.queue_bytes,
                seed=seed,
            )
        )

    def _vehicle(self, vid: int, key: bytes) -> _Vehicle:
        s = self.s
        controller = ControllerConfig(
            period_s=s.period_ms / 1e3, lat_max_ms=s.lat_max_ms, mode=s.mode,  # type: ignore[arg-type]
            split=s.split, precision=s.precision, accuracy_tolerance=s.accuracy_tolerance,
        )  # fmt: skip
        cfg = VehicleProtocolConfig(
            vehicle_id=vid, controller=controller, duration_s=s.duration_s,
            first_seq=int(EPOCH * 1e6), key=key, peer=("link", vid),
        )  # fmt: skip
        estimator = make_estimator(
            s.estimator,
            truth=lambda now: self.rate(now - EPOCH, vid),
            **({} if s.estimator == "oracle" else {"prior": s.prior_mbps}),
        )
        folder = s.out if s.vehicles == 1 else s.out / f"vehicle-{vid}"
        folder.mkdir(parents=True, exist_ok=True)
        first = self.vehicles.get(1) if vid > 1 else None  # its frame sizes serve every vehicle
        engine = EmulatedVehicleEngine(
            self.engine_profile, vehicle_id=vid, hmac_key=key, seed=s.seed,
            sizes_from=first.engine if first is not None else None,
            stamped_frames=self.lazy,  # re-stamped; tagged only if a slice reaches the tag
            tag_memo=self.tag_memo,
        )  # fmt: skip
        engine.warmup()
        seed = (s.seed * 1000 + vid) * 2
        if self.cells:  # the same seeds, drawn in the cell per member
            k = self.cell_of[vid]
            self.cells[cell_key("up", k)].add_member(vid, seed)
            self.cells[cell_key("down", k)].add_member(vid, seed + 1)
            up = down = None
        else:
            up = self._link(self._up_schedule, s.up_delay_ms, s.up_jitter_ms, s.loss, seed)
            down = self._link(
                self._down_schedule, s.down_delay_ms, s.down_jitter_ms, s.down_loss, seed + 1
            )
        return _Vehicle(
            vid=vid,
            protocol=VehicleProtocol(cfg, self.profile, estimator),
            engine=engine,
            up=up,
            down=down,
            telemetry=(folder / "telemetry.jsonl").open("w"),
            folder=folder,
        )

    def rate(self, t: float, vid: int = 1) -> float:
        """A vehicle's true uplink rate, Mbit/s, at link time ``t``: its link's; in a shared cell,
        its equal share of its cell's (the cell's rate over the cell's vehicles)."""
        k = self.cell_of[vid]
        r = self._up_schedules[k].rate_at_scalar(max(0.0, t)) / 1e6
        return r / self._members[k] if self.cells else r

    # -- the event heap ------------------------------------------------------------------------
    def _at(self, t: float, kind: str, what: Any) -> None:
        heapq.heappush(self._heap, (t, next(self._order), kind, what))

    def run(self) -> None:
        # The loop allocates many short-lived objects and few cycles: the collector runs less
        # often, and not over what was built before the run (settings restored after).
        thresholds = gc.get_threshold()
        gc.freeze()
        gc.set_threshold(max(thresholds[0], _GC_THRESHOLD), *thresholds[1:])
        try:
            self._run()
        finally:
            gc.set_threshold(*thresholds)
            gc.unfreeze()

    def _run(self) -> None:
        for v in self.vehicles.values():
            v.protocol.start(EPOCH)
            self._after_vehicle(v)
        while self._heap:
            t, _, kind, what = heapq.heappop(self._heap)
            if self._over(t):
                break
            self.now = max(self.now, t)
            self._handle(kind, what)
        for v in self.vehicles.values():
            v.protocol.close(self.now)
            self._drain_vehicle(v, compute=False)

    def _over(self, t: float) -> bool:
        """Whether the run ends before an event at ``t``: past the end, or past the last cycle
        with every vehicle done."""
        return t > self._end or (
            t > self._last_cycle and all(v.protocol.done for v in self.vehicles.values())
        )

    def _handle(self, kind: str, what: Any) -> None:
        now = self.now
        if kind == "vtimer":
            v = self.vehicles[what]
            if v.timer is not None and v.timer <= now:
                v.timer = None
                v.protocol.handle_timer(now)
                self._after_vehicle(v)
        elif kind == "vdone":
            v, ev, result = what
            if ev.onboard:
                v.protocol.onboard_done(ev.seq, result.timings, result.objects, result.cpm, now)
            else:
                v.protocol.frame_encoded(ev.seq, result.frame, result.timings, now)
            self._after_vehicle(v)
        elif kind == "up":  # ``what``: the vehicle and the link time of the delivery (exact)
            vid, link_t = what
            for d in self.vehicles[vid].up.pop_due(link_t):
                self._to_cloud(d.item, vid)
            self._after_cloud()
        elif kind == "down":
            vid, link_t = what
            v = self.vehicles[vid]
            for d in v.down.pop_due(link_t):
                self._to_vehicle(v, d.item)
            self._after_vehicle(v)
        elif kind == "cell":  # ``what``: the direction and the link time of its deadline (exact)
            self._cell_event(*what)
        elif kind == "ctimer":
            self._refresh_cloud_timer()
            if self._cloud_timer is not None and self._cloud_timer <= now:
                self._cloud_timer = None
                self.cloud.handle_timer(now)
                self._after_cloud()
                self._refresh_cloud_timer()  # what is left has its deadlines: the timer now
        elif kind == "crefresh":
            if self._cloud_dirty_since is not None and self._cloud_dirty_since + what <= now:
                self._refresh_cloud_timer()
        elif kind == "cdone":
            ticket, result = what
            if isinstance(result, ComputeResult):
                self.cloud.frame_computed(ticket, result, now)
            else:
                self.cloud.frame_failed(ticket, *result, now)
            self._after_cloud()

    # -- the shared cell ----------------------------------------------------------------------
    def _cell_now(self, key: str) -> float:
        """Link time now, never before the cell's last (float rounding of ``now - EPOCH``)."""
        return max(self.now - EPOCH, self.cells[key].now)

    def _cell_event(self, direction: str, link_t: float) -> None:
        """The cell's wake-up at link time ``link_t``, and every next one of this direction that
        would be the heap's next event (strictly before its head: an event pushed now comes after
        those of its time already there): handled here, as popped from the heap, in order."""
        cell = self.cells[direction]
        timers = self._cell_timers
        while True:
            if timers.get(direction) == link_t:
                timers[direction] = None
            self._pop_cell(direction, link_t)
            t = cell.next_deadline()
            if t is None or t == timers.get(direction):
                return  # nothing to arm (_arm_cell's test)
            timers[direction] = t
            at = EPOCH + t
            heap = self._heap
            if (heap and at >= heap[0][0]) or self._over(at):
                self._at(at, "cell", (direction, t))
                return
            self.now = max(self.now, at)
            link_t = t

    def _pop_cell(self, direction: str, link_t: float) -> None:
        """The cell's deliveries due by ``link_t``, handed to their receivers (the caller arms
        the cell again)."""
        cell = self.cells[direction]
        due = cell.pop_due(max(link_t, cell.now))
        if direction.startswith("up"):
            for d in due:
                if isinstance(d, TrainDelivery):
                    self._train_to_cloud(d)
                else:
                    self._to_cloud(d.item, d.member)
            if due:
                self._after_cloud()
        else:
            touched: dict[int, _Vehicle] = {}
            for d in due:
                v = touched.setdefault(d.member, self.vehicles[d.member])
                if isinstance(d, TrainDelivery):
                    for i in d.indices():
                        self._to_vehicle(v, d.items[i])
                else:
                    self._to_vehicle(v, d.item)
            for v in touched.values():
                self._after_vehicle(v)

    # -- datagrams into the cores (every call of a core's receive is here) ---------------------
    def _to_cloud(self, data: bytes, vid: int) -> None:
        self.cloud.receive_datagram(data, ("link", vid), self.now)

    def _train_to_cloud(self, d: TrainDelivery[bytes]) -> None:
        """A flow-level train: its first received datagram, the count, the message's bytes."""
        run = d.items
        assert isinstance(run, FragmentRun)  # the flow-level uplink carries the vehicles' runs
        first = run[next(d.indices())]
        self.cloud.receive_train(
            first, d.received, lambda: bytes(run.view), ("link", d.member),
            min(EPOCH + d.first_arrival_s, self.now), self.now,
        )  # fmt: skip

    def _to_vehicle(self, v: _Vehicle, data: bytes) -> None:
        v.protocol.receive_datagram(data, ("link", v.vid), self.now)

    def _arm_cell(self, direction: str) -> None:
        t = self.cells[direction].next_deadline()
        if t is not None and t != self._cell_timers.get(direction):
            self._cell_timers[direction] = t
            self._at(EPOCH + t, "cell", (direction, t))

    # -- a vehicle's outputs -------------------------------------------------------------------
    def _after_vehicle(self, v: _Vehicle) -> None:
        now = self.now
        self._drain_vehicle(v)
        if v.up is None:
            # Released in runs; the cell makes the datagrams it accepts (most are dropped).
            runs = v.protocol.runs_to_send(now)
            if runs:
                key = cell_key("up", self.cell_of[v.vid])
                cell = self.cells[key]
                t = self._cell_now(key)
                for run in runs:
                    if self.lazy:
                        cell.push_train(v.vid, run, run.size_groups(), t)
                    else:
                        for dgram in run:
                            cell.push(v.vid, dgram, len(dgram), t)
                self._arm_cell(key)
        else:
            for dgram, _peer in v.protocol.datagrams_to_send(now):
                offer = v.up.push(dgram, len(dgram), now - EPOCH)
                if offer.delivery_s is not None:
                    self._at(EPOCH + offer.delivery_s, "up", (v.vid, offer.delivery_s))
        timer = v.protocol.get_timer()
        if timer is not None and timer != v.timer:
            v.timer = timer
            self._at(max(timer, now), "vtimer", v.vid)

    def _drain_vehicle(self, v: _Vehicle, compute: bool = True) -> None:
        while (ev := v.protocol.next_event()) is not None:
            if isinstance(ev, ComputeFrame) and compute:
                self._compute_vehicle(v, ev)
            elif isinstance(ev, FrameEnded):
                self._emit(v, ev)

    def _compute_vehicle(self, v: _Vehicle, ev: ComputeFrame) -> None:
        try:
            if ev.onboard:
                res: Any = v.engine.onboard(
                    seq=ev.seq, precision=ev.precision, capture_time=ev.capture_time
                )
            else:
                assert ev.split is not None and ev.precision is not None
                res = v.engine.encode(
                    seq=ev.seq, split=ev.split, precision=ev.precision,
                    capture_time=ev.capture_time, send_time=self.now,
                )  # fmt: skip
        except ValueError as exc:
            kind = "onboard_error" if ev.onboard else "encode_error"
            v.protocol.compute_failed(ev.seq, f"{kind}:{type(exc).__name__}", self.now)
            return
        self._at(self.now + res.duration_s, "vdone", (v, ev, res))

    def _emit(self, v: _Vehicle, ev: FrameEnded) -> None:
        r = ev.result
        rec = telemetry_line(
            r, vehicle_id=v.vid, lat_max_ms=self.s.lat_max_ms, decode_cpm=False,
            bw_true_mbps=self.rate(r.capture_time - EPOCH, v.vid), engine=v.engine.name,
        )  # fmt: skip
        if r.cpm:
            rec["cpm_objects"], rec["cpm_decoded"] = self._count_cpm(r.cpm)
        v.telemetry.write(json.dumps(rec) + "\n")

    def _count_cpm(self, segments: tuple[bytes, ...] | list[bytes]) -> tuple[int | None, bool]:
        """The CPM's objects, as the live vehicle counts them (decoding it), once per content:
        the emulated engines' CPMs of one station differ only in their reference time, a
        fixed-width field at a fixed bit offset (:class:`~common.compute.emulated.CpmTemplate`),
        which the memo's key leaves out."""
        key = tuple(_without_bits(seg, self._cpm_time_offset, CPM_TIME_BITS) for seg in segments)
        hit = self._cpm_counts.get(key)
        if hit is None:
            hit = self._cpm_counts[key] = count_cpm_objects(segments)
        return hit

    # -- the cloud's outputs -------------------------------------------------------------------
    def _after_cloud(self) -> None:
        now = self.now
        while (ev := self.cloud.next_event()) is not None:
            if isinstance(ev, CloudCompute):
                self._compute_cloud(ev)
            elif isinstance(ev, (VehicleAdmitted, VehicleForgotten)):
                self.cloud_engine.forget(ev.vehicle_id)
        pushed: set[str] = set()
        for data, dest in self.cloud.datagrams_to_send(now):
            v = self.vehicles.get(dest[1]) if isinstance(dest, tuple) else None
            if v is None:
                continue
            if v.down is None:
                key = cell_key("down", self.cell_of[v.vid])
                self.cells[key].push(v.vid, data, len(data), self._cell_now(key))
                pushed.add(key)
                continue
            offer = v.down.push(data, len(data), now - EPOCH)
            if offer.delivery_s is not None:
                self._at(EPOCH + offer.delivery_s, "down", (v.vid, offer.delivery_s))
        for key in sorted(pushed):
            self._arm_cell(key)
        if self._cloud_dirty_since is None:
            self._cloud_dirty_since = now
            self._at(now + self._cloud_horizon, "crefresh", self._cloud_horizon)

    def _refresh_cloud_timer(self) -> None:
        """Ask the cloud for its timer if it changed since last asked; (re)schedule it."""
        if self._cloud_dirty_since is None:
            return
        self._cloud_dirty_since = None
        timer = self.cloud.get_timer()
        if timer is not None and timer != self._cloud_timer:
            self._cloud_timer = timer
            self._at(max(timer, self.now), "ctimer", None)

    def _compute_cloud(self, ev: CloudCompute) -> None:
        try:
            done = self.cloud_engine.process(ev.data, ev.vehicle_id)
        except FrameDecodeError as exc:
            self._at(self.now, "cdone", (ev.ticket, (FailureKind.BAD_FRAME, exc.reason, "")))
            return
        except ValueError as exc:
            failure = (FailureKind.BAD_CONTENT, type(exc).__name__, "")
            self._at(self.now, "cdone", (ev.ticket, failure))
            return
        result = ComputeResult(
            done.vehicle_id, done.seq, done.cpm, done.objects, dict(done.timings)
        )
        self._at(self.now + done.duration_s, "cdone", (ev.ticket, result))

    # -- records -------------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Close the telemetry files, write each vehicle's summary; the fleet's summary."""
        per_vehicle = {}
        for v in self.vehicles.values():
            v.telemetry.close()
            with (v.folder / "telemetry.jsonl").open() as f:
                records = [json.loads(x) for x in f if x.strip()]
            out = summarize(
                records, self.s.lat_max_ms, config_accuracies(self.profile),
                self.profile.accuracy_metric.name, self.profile.accuracy_metric.label,
            )  # fmt: skip
            # Frames that missed the bound or never got their reply (a lost frame is both).
            bad = sum(1 for r in records if r.get("violation") or r.get("lost"))
            out["violated_or_lost"] = bad
            out["violation_rate"] = bad / len(records) if records else None
            out["node"] = {"node": "vehicle", "vehicle_id": v.vid, "engine": v.engine.name,
                           **protocol_status(v.protocol, self.now)}  # fmt: skip
            out["estimates"] = estimates_summary(v.protocol.controller.estimates)
            out["settings"] = _settings_json(self.s)
            out["profile"] = self.profile.name
            out["engine"] = v.engine.name
            out["engine_config"] = v.engine.describe()
            out["level"] = "simulated"
            (v.folder / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
            per_vehicle[v.vid] = out
        return per_vehicle

    def cell_report(self) -> dict[str, Any]:
        """The shared cell's model and each vehicle's counters, up and down."""
        return {
            "sharing": FLOW_SHARING_MODEL if self.s.cell_model == "flow" else SHARING_MODEL,
            "cell_model": self.s.cell_model,
            "cells": self.s.cells,
            **{
                direction: {
                    str(vid): {
                        **self.cells[cell_key(direction, self.cell_of[vid])]
                        .counters(vid)
                        .as_dict(),
                        "popped_bytes": self.cells[
                            cell_key(direction, self.cell_of[vid])
                        ].delivered_bytes(vid),
                    }
                    for vid in self.vehicles
                }
                for direction in ("up", "down")
            },
        }

    def cloud_report(self) -> dict[str, Any]:
        return {
            "engine": self.cloud_engine.name,
            "engine_config": self.cloud_engine.describe(),
            "workers": self.s.workers,
            **self.cloud.status_report(self.now),
        }


def _without_bits(data: bytes, offset: int | None, width: int) -> tuple[int, int]:
    """``data``'s length and value with ``width`` bits from bit ``offset`` (from the first)
    cleared (all of it where ``offset`` is None or the data is shorter)."""
    n = 8 * len(data)
    x = int.from_bytes(data, "big")
    if offset is None or offset + width > n:
        return n, x
    return n, x & ~(((1 << width) - 1) << (n - offset - width))


def _settings_json(s: SimSettings) -> dict[str, Any]:
    return json.loads(s.model_dump_json())


def fleet_summary(per_vehicle: dict[int, dict[str, Any]], s: SimSettings) -> dict[str, Any]:
    frames = sum(x["frames"] for x in per_vehicle.values())
    bad = sum(x["violated_or_lost"] for x in per_vehicle.values())
    return {
        "level": "simulated",
        "vehicles": s.vehicles,
        "workers": s.workers,
        "frames": frames,
        "delivered": sum(x["delivered"] for x in per_vehicle.values()),
        "lost": sum(x["lost"] for x in per_vehicle.values()),
        "violations": sum(x["violations"] for x in per_vehicle.values()),
        "violated_or_lost": bad,
        "violation_rate": bad / frames if frames else None,
        "lat_max_ms": s.lat_max_ms,
        "accuracy": merge_accuracy(x["accuracy"] for x in per_vehicle.values()),
        "by_vehicle": {
            str(k): {
                k2: v[k2]
                for k2 in (
                    "frames",
                    "delivered",
                    "lost",
                    "violations",
                    "violation_rate",
                    "selection",
                    "accuracy",
                )
            }
            for k, v in per_vehicle.items()
        },
        "settings": _settings_json(s),
    }


def uplink_trace(s: SimSettings) -> Trace:
    """The run's uplink trace from its start: ``--trace``, ``--trace-cell`` or the synthetic
    one (x ``--trace-scale``), rotated by ``--trace-offset-s``."""
    if s.trace is not None:
        trace = load_trace(s.trace)
    elif s.trace_cell is not None:
        trace = get_cell(s.trace_cell).trace(seed=s.seed)
    else:
        scale = s.trace_scale if s.trace_scale is not None else default_trace_scale(s.profile)
        trace = synth_trace(seed=s.seed).scaled(scale)
    # Rotated at a sample's start (the offset rounded to whole samples): a regular series, as
    # the run folder's trace.csv must be.
    offset = round(s.trace_offset_s / trace.interval_s) * trace.interval_s
    return rotated(trace, offset) if offset % trace.duration_s else trace


def loop_note(s: SimSettings, trace: Trace) -> str | None:
    """One line when the uplink trace is shorter than the run (it loops), else None."""
    if trace.duration_s >= s.duration_s:
        return None
    return (
        f"note: the uplink trace {trace.name} lasts {trace.duration_s:g} s, the run "
        f"{s.duration_s:g} s: it loops ({s.duration_s / trace.duration_s:.1f} times)"
    )


def prepare_trace(s: SimSettings) -> Path:
    """The uplink trace into the run folder (``trace.csv``): :func:`uplink_trace`."""
    s.out.mkdir(parents=True, exist_ok=True)
    dst = s.out / "trace.csv"
    write_csv(uplink_trace(s), dst)
    return dst


def downlink_schedule(s: SimSettings) -> RateSchedule:
    """``--down-trace`` x ``--down-budget`` (looping), else the fixed ``--down-mbps``."""
    if s.down_trace is None:
        return RateSchedule.fixed(s.down_mbps)
    return RateSchedule.from_trace(load_trace(s.down_trace), budget=s.down_budget, loop=True)


def build_simulation(s: SimSettings, *, lazy: bool = True) -> Simulation:
    """The simulation of ``s``: its profile, its uplink trace (x budget, looping), its downlink.
    ``lazy=False`` makes every datagram and frame tag (:class:`Simulation`): the same files."""
    if not lazy and s.cell_model == "flow":
        raise ValueError("the flow-level cell carries the vehicles' runs: it runs lazily only")
    profile = load_profile(s.profile)  # a bad profile fails before the trace is made
    check_static_in_profile(s, profile)  # as the vehicle's: a static split the profile has
    trace = load_trace(prepare_trace(s))
    scheds = [
        RateSchedule.from_trace(
            rotated(trace, round(k * len(trace) / s.cells) * trace.interval_s) if k else trace,
            budget=s.budget,
            loop=True,
        )
        for k in range(s.cells)
    ]  # fmt: skip
    return Simulation(s, profile, scheds, downlink_schedule(s), lazy=lazy)


def run_simulation(s: SimSettings, *, lazy: bool = True) -> dict[str, Any]:
    """Simulate, write the run folder; returns the top-level summary (with the cloud's)."""
    sim = build_simulation(s, lazy=lazy)
    sim.run()
    per_vehicle = sim.finish()
    cloud = sim.cloud_report()
    (s.out / "cloud.json").write_text(json.dumps(cloud, indent=2, default=str) + "\n")
    if sim.cells:
        (s.out / "cell.json").write_text(json.dumps(sim.cell_report(), indent=2) + "\n")
    if s.vehicles == 1:
        return {**per_vehicle[1], "cloud": cloud}
    summary = fleet_summary(per_vehicle, s)
    (s.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return {**summary, "cloud": cloud}
