"""What ``bevsplit compare`` adds to a simulation of a live run: the live nodes' own overhead.

A live frame's end-to-end latency holds, beside its stages and its fragment train, what the link
model has too (both one-way delays, the first datagram's and the reply's transfer) and what only the
live nodes have: their I/O, loops, thread hand-offs and the overshoot of their timed waits. From the
telemetry of a delivered hybrid frame these split into two parts, by where the vehicle's latency
model sees them:

- the **send gap** (:func:`send_gaps`), ``e2e - network - residence - upload - local``: from the
  end of the local stages as timed to the frame's first datagram leaving (the frame's sealing, the
  wait's overshoot, the loop). No term of the vehicle's model learns it: it is a bias of every live
  prediction. The simulation gives it to the vehicle's compute (:class:`DelayedVehicleEngine`):
  the frame leaves that much later, with the same timed stages.
- the **rest of the round trip** (:func:`round_trip_rests`), ``network + residence - cloud``: the
  one-way delays, the reply, the nodes' hand-offs, and the cloud's time beyond its timed stages.
  The vehicle learns it (its downlink term and cloud term). The simulation has its own part of it
  (the link model's delays and transfers); what the live run's exceeds that by is added to the
  simulated downlink's delay, reply by reply (:class:`ExtraDelayModel`).

- the **first datagram's delay** (:func:`first_datagram_delays`): the first datagram of a train
  reaches the cloud's stamp later than the rest (the receiving threads wake from idle for it and
  are awake for the rest), so the train's span is short by that much and its goodput sample
  high (about 1 % on this machine). From the telemetry: ``upload * (sample / trace - 1)`` of a
  train within one second of the trace. The simulation delays the first datagram of every train
  on its uplink by it (:class:`ExtraDelayModel` with ``after_idle``).

All are drawn, per frame, reply and train, from the live run's own values (their **empirical
distribution**; :data:`OVERHEAD_MODELS` ``empirical``): on this machine the live overhead is not
uniform but a narrow body with a tail (status requests, the other jobs' load), and the share of
frames near the bound that miss it depends on that tail. ``uniform`` is the older model (one delay
plus a uniform jitter with the live run's mean and variance, :func:`uniform_model`), kept for
comparison. The draws are seeded by the simulation's seed: the same run and seed give the same
simulation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from common.wire.link_model import LinkConfig, LinkModel, LinkPipe, Offer

#: ``--overhead-model`` choices (see the module docstring).
OVERHEAD_MODELS = ("empirical", "uniform")
#: Slack after a train's upload before the next second of the trace may start (the one-way
#: delay and the stamps), ms: :func:`first_datagram_delays`.
TRAIN_MARGIN_MS = 10.0
#: Mixed into the simulation's seed for the overhead's draws (they do not disturb the link's).
DRAW_SEED = 0x0C0FFEE


def _usable(r: Mapping[str, Any]) -> bool:
    return (
        not r.get("lost")
        and not r.get("fallback")
        and all(
            r.get(k) is not None
            for k in ("e2e_ms", "local_ms", "upload_ms", "cloud_ms", "residence_ms", "network_ms")
        )
    )


def send_gaps(records: Iterable[Mapping[str, Any]]) -> list[float]:
    """Per delivered hybrid frame, ms: ``e2e - network - residence - upload - local`` (the time
    between its timed local stages and its first datagram, which no learned term holds)."""
    return [
        float(r["e2e_ms"]) - float(r["network_ms"]) - float(r["residence_ms"])
        - float(r["upload_ms"]) - float(r["local_ms"])
        for r in records
        if _usable(r)
    ]  # fmt: skip


def _rest(r: Mapping[str, Any]) -> float | None:
    if not _usable(r):
        return None
    return float(r["network_ms"]) + float(r["residence_ms"]) - float(r["cloud_ms"])


def round_trip_rests(records: Iterable[Mapping[str, Any]]) -> list[float]:
    """Per delivered hybrid frame, ms: ``network + residence - cloud`` (the round trip's
    bandwidth-independent rest and the cloud's time beyond its timed stages)."""
    return [x for x in map(_rest, records) if x is not None]


def first_datagram_delays(
    records: Iterable[Mapping[str, Any]], link_time: Callable[[float], float]
) -> list[float]:
    """Per delivered train of two or more datagrams that lies within one second of the trace
    (``link_time``: a capture time on the link's axis, where the trace's seconds start), ms:
    ``upload * (sample / trace - 1)``, how much later than the train's rate says its first
    datagram was stamped. Trains across a second's edge are left out (the rate changes there)."""
    out = []
    for r in records:
        if not _usable(r) or int(r.get("fragments") or 0) < 2:
            continue
        sample, true, up = r.get("bw_sample_mbps"), r.get("bw_true_mbps"), float(r["upload_ms"])
        if not sample or not true or up <= 0:
            continue
        start = link_time(float(r["capture_time"])) + float(r["local_ms"]) / 1e3
        end = start + (up + TRAIN_MARGIN_MS) / 1e3
        if math.floor(start) == math.floor(end):
            out.append(up * (float(sample) / float(true) - 1.0))
    return out


def uniform_model(live: Sequence[float], sim: Sequence[float]) -> dict[str, float]:
    """The downlink delay and uniform jitter that give the simulated overhead the live one's mean
    and variance: jitter ``J`` in ``[0, J]`` adds ``J / 2`` to the mean and ``J**2 / 12`` to the
    variance, so ``J = sqrt(12 * (var_live - var_sim))`` (0 if the live one varies less) and the
    delay the rest of the mean's excess (``J`` shrunk to keep that at or above 0)."""
    excess = float(np.mean(live) - np.mean(sim))
    spread = max(0.0, float(np.var(live) - np.var(sim)))
    jitter = min(math.sqrt(12.0 * spread), 2.0 * max(0.0, excess))
    return {"delay_ms": max(0.0, excess - jitter / 2.0), "jitter_ms": jitter}


def extra_delays(live: Sequence[Mapping[str, Any]], sim: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """What each live frame's rest of the round trip exceeds the simulated frame's of the same
    cycle by, ms (at least 0; cycles with both delivered): the values the simulated downlink's
    extra delay is drawn from. Cycle by cycle, because the simulation's own rest moves with the
    trace (the first datagram's transfer), which both runs replay from the same offset."""
    pairs = [(a, b) for a, b in zip(map(_rest, live), map(_rest, sim), strict=False)
             if a is not None and b is not None]  # fmt: skip
    return np.maximum(0.0, np.array([a - b for a, b in pairs], float))


class ExtraDelayModel(LinkModel):
    """A :class:`LinkModel` whose every delivery comes a drawn extra delay later (seconds, drawn
    from ``draws_s`` with ``rng``), still in order; with ``after_idle`` only a datagram offered to
    an idle serialiser (the first of a train) gets one."""

    def __init__(
        self,
        config: LinkConfig,
        draws_s: np.ndarray,
        rng: np.random.Generator,
        after_idle: bool = False,
    ) -> None:
        draws = np.asarray(draws_s, float)
        if len(draws) == 0 or not np.all(np.isfinite(draws)) or np.any(draws < 0):
            raise ValueError("extra delays: need at least one finite value >= 0")
        super().__init__(config)
        self._draws = draws
        self._draw_rng = rng
        self._extra_last = -math.inf
        self.after_idle = after_idle

    def offer(self, size_bytes: int, now: float) -> Offer:
        idle = now >= self.busy_until
        offer = super().offer(size_bytes, now)
        if offer.delivery_s is None or not math.isfinite(offer.delivery_s):
            return offer
        extra = 0.0
        if idle or not self.after_idle:
            extra = float(self._draws[self._draw_rng.integers(len(self._draws))])
        due = max(offer.delivery_s + extra, self._extra_last)
        self._extra_last = due
        return replace(offer, delivery_s=due)


def extra_delay_pipe(
    config: LinkConfig, draws_s: np.ndarray, rng: np.random.Generator, after_idle: bool = False
) -> LinkPipe:
    """A :class:`LinkPipe` over an :class:`ExtraDelayModel`."""
    pipe: LinkPipe = LinkPipe(config)
    pipe.model = ExtraDelayModel(config, draws_s, rng, after_idle)
    return pipe


class DelayedVehicleEngine:
    """A vehicle engine whose frames leave a drawn delay (ms, from ``gaps_ms``) after their timed
    stages: the result's ``duration_s`` grows, its timings do not. Everything else is the
    wrapped engine's."""

    def __init__(self, engine: Any, gaps_ms: Sequence[float], rng: np.random.Generator) -> None:
        gaps = np.maximum(0.0, np.asarray(gaps_ms, float))
        if len(gaps) == 0 or not np.all(np.isfinite(gaps)):
            raise ValueError("send gaps: need at least one finite value")
        self._engine = engine
        self._gaps_s = gaps / 1e3
        self._rng = rng

    def encode(self, **kw: Any) -> Any:
        res = self._engine.encode(**kw)
        gap = float(self._gaps_s[self._rng.integers(len(self._gaps_s))])
        return replace(res, duration_s=res.duration_s + gap)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._engine, name)


def apply_overhead(
    sim: Any,
    *,
    seed: int,
    extra_ms: np.ndarray | None,
    gaps_ms: Sequence[float] | None,
    first_ms: Sequence[float] | None = None,
) -> None:
    """Give a built :class:`bevsplit.simulation.Simulation` (one link per vehicle) the live
    overhead: each vehicle's downlink an :func:`extra_delay_pipe` drawing from ``extra_ms``, its
    engine a :class:`DelayedVehicleEngine` drawing from ``gaps_ms``, its uplink's first datagram of
    every train a delay drawn from ``first_ms`` (at least 0; each None or empty: left as it is)."""
    for v in sim.vehicles.values():
        if v.down is None or v.up is None:
            raise ValueError("the overhead model needs a link per vehicle (not a shared cell)")
        rngs = [np.random.default_rng([seed, DRAW_SEED, v.vid, k]) for k in range(3)]
        if extra_ms is not None and len(extra_ms):
            v.down = extra_delay_pipe(v.down.model.config, np.asarray(extra_ms) / 1e3, rngs[0])
        if gaps_ms is not None and len(gaps_ms):
            v.engine = DelayedVehicleEngine(v.engine, gaps_ms, rngs[1])
        if first_ms is not None and len(first_ms):
            first = np.maximum(0.0, np.asarray(first_ms, float)) / 1e3
            v.up = extra_delay_pipe(v.up.model.config, first, rngs[2], after_idle=True)
