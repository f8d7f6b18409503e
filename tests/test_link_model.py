"""The sans-IO link model: schedule integration, serialisation, queue, loss, delay and rate accuracy.

Everything runs in virtual time (injected ``now``) with seeded randomness.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.adaptation.traces import synth_trace
from common.wire.link_model import (
    DropReason,
    LinkConfig,
    LinkModel,
    LinkPipe,
    RateMeter,
    RateSchedule,
)


def step_schedule() -> RateSchedule:
    # 8 Mbit/s over [0, 1), dead over [1, 2), 16 Mbit/s over [2, 3), looping every 3 s.
    return RateSchedule(np.array([0.0, 1.0, 2.0]), np.array([8e6, 0.0, 16e6]), period_s=3.0)


# -- schedule --------------------------------------------------------------------------------------


def test_schedule_integrates_exactly_across_segment_boundaries():
    s = step_schedule()
    assert s.bits_per_period == 24e6
    assert s.cumulative_bits(0.5) == pytest.approx(4e6)
    assert s.cumulative_bits(1.7) == pytest.approx(8e6)  # nothing during the dead second
    assert s.cumulative_bits(2.25) == pytest.approx(12e6)
    assert s.cumulative_bits(4.5) == pytest.approx(24e6 + 8e6)  # looped into the next period
    # 9 Mbit from t=0.5: 4 Mbit by t=1, nothing until t=2, then 5 Mbit at 16 Mbit/s = 0.3125 s.
    assert s.time_to_send(9e6, 0.5) == pytest.approx(2.3125)
    # A transfer spanning a whole period plus a bit: 24 Mbit from t=0.5 ends at 3.5 exactly.
    assert s.time_to_send(24e6, 0.5) == pytest.approx(3.5)
    # Ending exactly at a boundary gives the boundary, not the end of the dead segment after it.
    assert s.time_to_send(8e6, 0.0) == pytest.approx(1.0)
    assert s.time_to_send(0.0, 1.3) == 1.3


def test_schedule_vectorised_matches_scalar():
    s = step_schedule()
    rng = np.random.default_rng(1)
    starts = rng.uniform(0, 10, 200)
    bits = rng.uniform(0, 5e7, 200)
    vec = s.time_to_send(bits, starts)
    scalar = np.array([s.time_to_send(b, t) for b, t in zip(bits, starts, strict=True)])
    np.testing.assert_allclose(vec, scalar)
    fast = [s.time_to_send_scalar(float(b), float(t)) for b, t in zip(bits, starts, strict=True)]
    np.testing.assert_allclose(fast, vec, rtol=1e-12)
    np.testing.assert_allclose(s.bits_between(starts, vec), bits, rtol=1e-9, atol=1e-3)


def test_zero_rate_segment_holds_departures_and_dead_schedule_never_sends():
    s = RateSchedule(np.array([0.0, 1.0, 5.0]), np.array([8e6, 0.0, 8e6]))  # last holds forever
    model = LinkModel(LinkConfig(s, queue_limit_bytes=None))
    off = model.offer(1000, 1.5)
    assert off.start_s == 1.5
    assert off.departure_s == pytest.approx(5.0 + 1000 * 8 / 8e6)
    dead = RateSchedule(np.array([0.0]), np.array([0.0]), period_s=10.0)
    assert dead.time_to_send(1.0, 3.0) == math.inf
    m = LinkModel(LinkConfig(dead, queue_limit_bytes=10_000))
    offers = [m.offer(1000, 0.1 * i) for i in range(12)]
    assert all(o.departure_s == math.inf for o in offers[:10])
    assert [o.drop for o in offers[10:]] == [DropReason.QUEUE, DropReason.QUEUE]


def test_from_trace_applies_budget_and_loops():
    trace = synth_trace(mean_mbps=20.0, std_mbps=5.0, duration_s=30.0, seed=3)
    s = RateSchedule.from_trace(trace, budget=0.5)
    t = np.array([0.0, 0.5, 7.2, 29.99])
    np.testing.assert_allclose(s.rate_at(t), 0.5e6 * trace.rate_at(t))
    np.testing.assert_allclose(s.rate_at(t + 30.0), s.rate_at(t))
    assert s.bits_per_period == pytest.approx(0.5e6 * trace.mbps.sum() * trace.interval_s)
    held = RateSchedule.from_trace(trace, loop=False)
    assert held.rate_at(100.0) == pytest.approx(1e6 * trace.mbps[-1])


@pytest.mark.parametrize(
    ("starts", "rates", "period"),
    [
        ([0.0, 1.0], [1e6], None),
        ([0.5], [1e6], None),
        ([0.0, 1.0, 1.0], [1.0, 1.0, 1.0], None),
        ([0.0], [-1.0], None),
        ([0.0, 2.0], [1.0, 1.0], 1.5),
    ],
)
def test_schedule_rejects_bad_input(starts, rates, period):
    with pytest.raises(ValueError):
        RateSchedule(np.array(starts), np.array(rates), period_s=period)


# -- serialisation and queue ------------------------------------------------------------------------


def test_fixed_rate_serialises_back_to_back():
    model = LinkModel(LinkConfig(RateSchedule.fixed(10.0), queue_limit_bytes=None))
    offers = [model.offer(1250, 0.0) for _ in range(5)]  # 1250 B = 1 ms at 10 Mbit/s
    np.testing.assert_allclose([o.departure_s for o in offers], [0.001 * (i + 1) for i in range(5)])
    late = model.offer(1250, 1.0)  # after an idle gap the server starts at the arrival
    assert late.start_s == 1.0
    assert late.departure_s == pytest.approx(1.001)


def test_drop_tail_queue_limit_in_bytes():
    model = LinkModel(LinkConfig(RateSchedule.fixed(1.0), queue_limit_bytes=5000))
    burst = [model.offer(1000, 0.0) for _ in range(8)]
    assert [o.drop for o in burst] == [None] * 5 + [DropReason.QUEUE] * 3
    assert model.backlog_bytes(0.0) == 5000
    # 1000 B take 8 ms at 1 Mbit/s: once the first has left there is room for exactly one more.
    assert model.offer(1000, 0.0081).drop is None
    assert model.offer(1000, 0.0081).drop is DropReason.QUEUE
    assert model.offer(6000, 0.5).drop is DropReason.OVERSIZE
    c = model.counters.as_dict()
    assert c["offered"] == 11
    assert c["dropped"] == {"queue": 4, "loss": 0, "oversize": 1}
    assert c["serialised"] == 6


def test_random_loss_rate_and_seed():
    def run(seed: int) -> list[bool]:
        m = LinkModel(LinkConfig(RateSchedule.fixed(100.0), loss=0.1, seed=seed))
        return [m.offer(100, i * 1e-3).drop is DropReason.LOSS for i in range(20_000)]

    a, b, c = run(7), run(7), run(8)
    assert a == b
    assert a != c
    assert abs(np.mean(a) - 0.1) < 0.01
    # A lost datagram still occupied the medium.
    m = LinkModel(LinkConfig(RateSchedule.fixed(8.0), loss=1.0))
    first, second = m.offer(1000, 0.0), m.offer(1000, 0.0)
    assert first.drop is DropReason.LOSS and first.departure_s == pytest.approx(0.001)
    assert second.start_s == pytest.approx(0.001)


@pytest.mark.parametrize("reorder", [False, True])
def test_delay_and_jitter_bounds(reorder):
    delay, jitter = 0.02, 0.01
    m = LinkModel(
        LinkConfig(RateSchedule.fixed(50.0), delay_s=delay, jitter_s=jitter, reorder=reorder)
    )
    offers = [m.offer(1000, i * 2e-4) for i in range(3000)]
    prop = np.array([o.delivery_s - o.departure_s for o in offers])
    assert prop.min() >= delay - 1e-12
    assert prop.max() <= delay + jitter + 1e-12
    if reorder:  # in order, a datagram may wait for its predecessor and the spread narrows
        assert prop.max() - prop.min() > 0.9 * jitter  # the jitter is really there
    deliveries = np.array([o.delivery_s for o in offers])
    in_order = bool(np.all(np.diff(deliveries) >= 0))
    assert in_order is not reorder


def test_pipe_holds_items_until_due():
    pipe: LinkPipe[bytes] = LinkPipe(LinkConfig(RateSchedule.fixed(8.0), delay_s=0.01))
    pipe.push(b"a", 1000, 0.0)  # departs 1 ms, due 11 ms
    pipe.push(b"b", 1000, 0.0)  # departs 2 ms, due 12 ms
    assert pipe.next_deadline() == pytest.approx(0.011)
    assert pipe.pop_due(0.0105) == []
    got = pipe.pop_due(0.0115)
    assert [d.item for d in got] == [b"a"]
    assert [d.item for d in pipe.pop_due(1.0)] == [b"b"]
    assert pipe.next_deadline() is None
    assert pipe.popped_bytes == 2000 and pipe.in_flight_bytes == 0


def test_time_cannot_go_backwards():
    m = LinkModel(LinkConfig(RateSchedule.fixed(1.0)))
    m.offer(10, 1.0)
    with pytest.raises(ValueError, match="backwards"):
        m.offer(10, 0.5)


# -- per-second rate accuracy -----------------------------------------------------------------------


def _saturate(schedule: RateSchedule, seconds: float, size: int, offered_mbps: float):
    model = LinkModel(LinkConfig(schedule, queue_limit_bytes=200_000, loss=0.05, seed=1))
    meter = RateMeter(schedule)
    model.busy_listener = meter.busy
    gap = size * 8 / (offered_mbps * 1e6)
    offers = []
    for i in range(int(seconds / gap)):
        o = model.offer(size, i * gap)
        offers.append(o)
    return model, meter, offers


def test_rate_accuracy_per_second_under_load():
    trace = synth_trace(mean_mbps=20.0, std_mbps=8.0, duration_s=20.0, seed=5)
    schedule = RateSchedule.from_trace(trace, budget=0.5)
    peak = float(schedule.rates_bps.max()) / 1e6
    model, meter, offers = _saturate(schedule, 25.0, 1200, offered_mbps=2 * peak)
    for o in offers:
        if o.start_s is not None and math.isfinite(o.departure_s):
            meter.record(o.size_bytes, o.start_s, o.departure_s)
    meter.finish(24.0)
    acc = meter.accuracy()
    assert acc["busy_seconds"] >= 22  # looped past the trace's end, every second busy
    assert acc["max_abs_error"] < 0.03
    assert acc["within_3pct"] == 1.0
    assert model.counters.dropped["queue"] > 0  # the offered load really exceeded the rate


def test_rate_meter_catches_a_late_driver():
    """The meter is not a tautology: bytes that leave late land in the wrong seconds."""
    schedule = RateSchedule(np.array([0.0, 1.0, 2.0, 3.0]), np.array([4e6, 12e6, 2e6, 8e6]), 4.0)
    _, meter, offers = _saturate(schedule, 8.0, 1000, offered_mbps=30.0)
    for o in offers:
        if o.start_s is not None:
            meter.record(o.size_bytes, o.start_s + 0.3, o.departure_s + 0.3)  # 300 ms late
    meter.finish(7.0)
    assert meter.accuracy()["max_abs_error"] > 0.2


# -- properties -------------------------------------------------------------------------------------


schedules = st.builds(
    lambda rates, widths, loop: RateSchedule(
        np.concatenate([[0.0], np.cumsum(widths[:-1])]),
        np.array(rates) * 1e6,
        period_s=float(np.sum(widths)) if loop else None,
    ),
    st.lists(st.sampled_from([0.0, 0.5, 1.0, 3.0, 10.0, 40.0]), min_size=4, max_size=4).filter(
        lambda r: any(x > 0 for x in r)
    ),
    st.lists(st.floats(0.05, 2.0), min_size=4, max_size=4),
    st.booleans(),
)


@settings(max_examples=150, deadline=None)
@given(
    schedule=schedules,
    arrivals=st.lists(
        st.tuples(st.floats(0.0, 0.3), st.integers(1, 8190)), min_size=1, max_size=60
    ),
)
def test_departures_non_decreasing_and_never_faster_than_schedule(schedule, arrivals):
    model = LinkModel(LinkConfig(schedule, queue_limit_bytes=None))
    now, prev_dep = 0.0, 0.0
    for gap, size in arrivals:
        now += gap
        o = model.offer(size, now)
        if not math.isfinite(o.departure_s):  # non-looping schedule that ends dead
            assert schedule.period_s is None and schedule.rates_bps[-1] == 0
            return
        assert o.start_s == pytest.approx(max(now, prev_dep), abs=1e-12)
        assert o.departure_s >= prev_dep
        carried = schedule.bits_between(o.start_s, o.departure_s)
        assert carried == pytest.approx(size * 8, rel=1e-6, abs=1e-3)
        # Never faster: just before the departure the schedule has not yet carried the bits.
        if o.departure_s - o.start_s > 1e-6:
            assert schedule.bits_between(o.start_s, o.departure_s - 1e-6) < size * 8
        prev_dep = o.departure_s


@settings(max_examples=200, deadline=None)
@given(schedule=schedules, start=st.floats(0.0, 50.0), bits=st.floats(0.0, 1e8))
def test_time_to_send_inverts_bits_between(schedule, start, bits):
    t = schedule.time_to_send(bits, start)
    assert schedule.time_to_send_scalar(bits, start) == pytest.approx(t, rel=1e-12, abs=1e-12)
    if math.isinf(t):
        assert schedule.period_s is None and schedule.rates_bps[-1] == 0
        return
    assert t >= start
    assert schedule.bits_between(start, t) == pytest.approx(bits, rel=1e-7, abs=1e-2)
