"""The shared cell (common/wire/cell.py): round-robin service of per-vehicle queues, on injected time."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire.cell import CellConfig, SharedCell
from common.wire.link_model import DropReason, LinkConfig, LinkPipe, RateSchedule

MBPS = 1e6


def stepped(rates_mbps: list[float], step_s: float = 0.5) -> RateSchedule:
    starts = np.arange(len(rates_mbps)) * step_s
    return RateSchedule(starts, np.asarray(rates_mbps) * MBPS, period_s=len(rates_mbps) * step_s)


def drain(cell: SharedCell, until: float = 1e6) -> list:
    """Every delivery left, stepping through the cell's deadlines."""
    out = []
    while (t := cell.next_deadline()) is not None and t <= until:
        out.extend(cell.pop_due(t))
    return out


# An offer: (member, size, gap after the previous offer in seconds)
offers = st.lists(
    st.tuples(st.integers(0, 3), st.integers(0, 3000), st.floats(0, 0.01)), max_size=120
)
rates = st.lists(st.floats(0.5, 50), min_size=1, max_size=6)


@settings(max_examples=60, deadline=None)
@given(
    offers=offers,
    rates=rates,
    loss=st.sampled_from([0.0, 0.1]),
    limit=st.sampled_from([None, 2000, 20_000]),
    jitter=st.sampled_from([0.0, 0.003]),
)
def test_bytes_are_conserved(offers, rates, loss, limit, jitter):
    cell: SharedCell[int] = SharedCell(
        CellConfig(stepped(rates), delay_s=0.002, jitter_s=jitter, loss=loss,
                   queue_limit_bytes=limit, seed=1)
    )  # fmt: skip
    for m in range(4):
        cell.add_member(m, seed=10 + m)
    now, pushed = 0.0, {}
    got: list = []
    for i, (m, size, gap) in enumerate(offers):
        now += gap
        got.extend(cell.pop_due(now))
        a = cell.push(m, i, size, now)
        if a.accepted:
            pushed[i] = (m, size)
        else:
            assert a.drop in (DropReason.QUEUE, DropReason.OVERSIZE)
    got.extend(drain(cell))
    items = [d.item for d in got]
    assert len(items) == len(set(items))  # nothing twice
    assert set(items) <= set(pushed)  # nothing that was not accepted
    for m in range(4):
        c = cell.counters(m)
        dropped = sum(c.dropped_bytes.values())
        mine = [d for d in got if d.member == m]
        assert all(pushed[d.item] == (m, d.size_bytes) for d in mine)
        # offered = delivered + dropped (queue, oversize, loss): nothing left once drained
        assert c.offered_bytes == sum(d.size_bytes for d in mine) + dropped
        assert cell.backlog_bytes(m, 1e6) == 0
    assert cell.in_flight() == 0


@settings(max_examples=60, deadline=None)
@given(offers=offers, rates=rates, n=st.integers(1, 4))
def test_the_cell_never_carries_more_than_its_capacity(offers, rates, n):
    sched = stepped(rates)
    cell: SharedCell[int] = SharedCell(CellConfig(sched, queue_limit_bytes=None))
    for m in range(4):
        cell.add_member(m, seed=m)
    now = 0.0
    got = []
    for i, (m, size, gap) in enumerate(offers):
        now += gap
        got.extend(cell.pop_due(now))
        cell.push(m % n, i, size, now)
    got.extend(drain(cell))
    # The medium holds one datagram at a time: serialisations never overlap and each lasts
    # exactly as long as the schedule needs for its bits.
    spans = sorted((d.start_s, d.departure_s, d.size_bytes) for d in got)
    for (_, end0, _), (start1, _, _) in itertools.pairwise(spans):
        assert start1 >= end0 - 1e-12
    for start, end, size in spans:
        carried = sched.cumulative_bits(end) - sched.cumulative_bits(start)
        assert carried == pytest.approx(size * 8, rel=1e-9, abs=1e-6)
    # Hence any window's bytes, of one vehicle or all, are within the capacity of the window.
    if spans:
        t0, t1 = spans[0][0], spans[-1][1]
        total_bits = 8 * sum(s for _, _, s in spans)
        cap = sched.cumulative_bits(t1) - sched.cumulative_bits(t0)
        assert total_bits <= cap * (1 + 1e-9) + 1e-6


@settings(max_examples=60, deadline=None)
@given(
    offers=st.lists(st.tuples(st.integers(0, 3000), st.floats(0, 0.01)), max_size=150),
    rates=rates,
    loss=st.sampled_from([0.0, 0.2]),
    jitter=st.sampled_from([0.0, 0.004]),
    limit=st.sampled_from([None, 3000, 30_000]),
)
def test_one_active_vehicle_sees_exactly_a_single_link(offers, rates, loss, jitter, limit):
    sched = stepped(rates)
    cell: SharedCell[int] = SharedCell(
        CellConfig(sched, delay_s=0.005, jitter_s=jitter, loss=loss, queue_limit_bytes=limit)
    )
    cell.add_member(7, seed=42)
    cell.add_member(8, seed=43)  # present, never sends
    pipe: LinkPipe[int] = LinkPipe(
        LinkConfig(sched, delay_s=0.005, jitter_s=jitter, loss=loss, queue_limit_bytes=limit,
                   seed=42)
    )  # fmt: skip
    now = 0.0
    expected: dict[int, float] = {}
    got = []
    for i, (size, gap) in enumerate(offers):
        now += gap
        got.extend(cell.pop_due(now))
        a = cell.push(7, i, size, now)
        o = pipe.push(i, size, now)
        assert a.drop == (o.drop if o.drop != DropReason.LOSS else None)
        if o.delivery_s is not None:
            expected[i] = o.delivery_s
    got.extend(drain(cell))
    assert {d.item: d.delivery_s for d in got} == expected
    assert [d.item for d in got] == sorted(expected, key=lambda k: (expected[k], k))
    c7, p = cell.counters(7), pipe.model.counters
    assert c7.dropped == p.dropped and c7.delivered_bytes == p.delivered_bytes


@pytest.mark.parametrize("n", [1, 2, 5, 10])
def test_n_equal_vehicles_each_get_a_share_of_one_nth(n):
    sched = RateSchedule.fixed(10.0)  # 10 Mbit/s
    cell: SharedCell[tuple[int, int]] = SharedCell(CellConfig(sched, queue_limit_bytes=None))
    for m in range(n):
        cell.add_member(m, seed=m)
    # Every vehicle offers 2 s worth of the whole cell at t=0, in 1200-byte datagrams, one vehicle
    # after the other: FIFO would serve vehicle 0 first; sharing serves them together.
    per = int(2 * 10e6 / 8 / 1200)
    for m in range(n):
        for k in range(per):
            cell.push(m, (m, k), 1200, 0.0)
    got = drain(cell, until=1.0)  # the first simulated second
    by_member = [sum(d.size_bytes for d in got if d.member == m) for m in range(n)]
    share = 10e6 / 8 / n
    for b in by_member:
        assert abs(b - share) <= 1200  # within one datagram of 1/N
    assert sum(by_member) == pytest.approx(10e6 / 8, abs=1200)


def test_an_idle_vehicles_share_goes_to_the_busy_ones_and_a_late_one_joins():
    cell: SharedCell[int] = SharedCell(CellConfig(RateSchedule.fixed(8.0), queue_limit_bytes=None))
    for m in range(3):
        cell.add_member(m, seed=m)
    for k in range(2000):  # 1 kB datagrams: 1 ms each at 8 Mbit/s
        cell.push(0, k, 1000, 0.0)
        cell.push(1, k, 1000, 0.0)
    first = drain(cell, until=0.5)
    a = [sum(d.size_bytes for d in first if d.member == m) for m in range(3)]
    assert abs(a[0] - 250_000) <= 1000 and abs(a[1] - 250_000) <= 1000 and a[2] == 0
    for k in range(1000):
        cell.push(2, k, 1000, 0.5)
    second = [d for d in drain(cell, until=1.1) if d.start_s >= 0.5 and d.departure_s <= 1.1]
    b = [sum(d.size_bytes for d in second if d.member == m) for m in range(3)]
    for x in b:
        assert abs(x - 200_000) <= 2000  # a third each of 0.6 s at 1 MB/s


def test_queue_limits_drop_per_vehicle_as_stated():
    cell: SharedCell[int] = SharedCell(
        CellConfig(RateSchedule.fixed(1.0), queue_limit_bytes=3000)  # 1 Mbit/s: 8 ms a kB
    )
    cell.add_member(1, seed=1)
    cell.add_member(2, seed=2)
    assert [cell.push(1, k, 1000, 0.0).accepted for k in range(4)] == [True, True, True, False]
    assert cell.push(1, 9, 1000, 0.0).drop == DropReason.QUEUE
    assert cell.push(1, 10, 3001, 0.0).drop == DropReason.OVERSIZE
    # The other vehicle's queue is its own.
    assert all(cell.push(2, k, 1000, 0.0).accepted for k in range(3))
    # The first datagram left at 8 ms (vehicle 1 was served first): one kB of room for vehicle 1.
    assert cell.backlog_bytes(1, 0.008) == 2000
    assert cell.push(1, 11, 1000, 0.008).accepted
    assert not cell.push(1, 12, 1000, 0.008).accepted
    c = cell.counters(1)
    assert c.dropped["queue"] == 3 and c.dropped["oversize"] == 1
    assert c.dropped_bytes["queue"] == 3000 and c.dropped_bytes["oversize"] == 3001


def test_a_dead_cell_never_delivers_and_bad_input_is_refused():
    cell: SharedCell[int] = SharedCell(CellConfig(RateSchedule.fixed(0.0)))
    cell.add_member(1, seed=1)
    assert cell.push(1, 1, 100, 0.0).accepted
    assert cell.next_deadline() is None and cell.pop_due(100.0) == []
    assert math.isinf(cell.busy_until)
    with pytest.raises(ValueError, match="not in the cell"):
        cell.push(5, 1, 100, 100.0)
    with pytest.raises(ValueError, match="backwards"):
        cell.push(1, 1, 100, 1.0)
    with pytest.raises(ValueError, match="already"):
        cell.add_member(1, seed=3)
    with pytest.raises(ValueError, match="loss"):
        CellConfig(RateSchedule.fixed(1.0), loss=2.0)


class _Items:
    """A train's items, made on demand; records which ones the cell asked for."""

    def __init__(self, base: int, n: int) -> None:
        self.base, self.n, self.asked = base, n, []

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, j: int) -> int:
        self.asked.append(j)
        return self.base + j


# A train: (member, [(size, how many), ...], gap before it in seconds)
trains = st.lists(
    st.tuples(
        st.integers(0, 2),
        st.lists(st.tuples(st.integers(0, 2500), st.integers(0, 12)), min_size=1, max_size=3),
        st.floats(0, 0.02),
    ),
    max_size=40,
)


@settings(max_examples=80, deadline=None)
@given(
    trains=trains,
    rates=rates,
    loss=st.sampled_from([0.0, 0.15]),
    jitter=st.sampled_from([0.0, 0.002]),
    delay=st.sampled_from([0.0, 0.004]),
    limit=st.sampled_from([None, 1500, 6000, 25_000]),
)
def test_a_train_is_exactly_its_datagrams_pushed_one_by_one(
    trains, rates, loss, jitter, delay, limit
):
    def cell() -> SharedCell[int]:
        c: SharedCell[int] = SharedCell(
            CellConfig(stepped(rates), delay_s=delay, jitter_s=jitter, loss=loss,
                       queue_limit_bytes=limit)
        )  # fmt: skip
        for m in range(3):
            c.add_member(m, seed=20 + m)
        return c

    one, batch = cell(), cell()
    now, base = 0.0, 0
    got_one: list = []
    got_batch: list = []
    for m, groups, gap in trains:
        now += gap
        got_one.extend(one.pop_due(now))
        got_batch.extend(batch.pop_due(now))
        sizes = [size for size, n in groups for _ in range(n)]
        accepted = [j for j, size in enumerate(sizes) if one.push(m, base + j, size, now).accepted]
        items = _Items(base, len(sizes))
        a = batch.push_train(m, items, groups, now)
        # Only the accepted datagrams were made, in order; the counts add up.
        assert items.asked == accepted
        assert (a.offered, a.accepted) == (len(sizes), len(accepted))
        assert a.accepted + a.dropped_queue + a.dropped_oversize == a.offered
        base += len(sizes)
    got_one.extend(drain(one))
    got_batch.extend(drain(batch))
    assert got_batch == got_one  # the same deliveries, times and order
    for m in range(3):
        assert batch.counters(m).as_dict() == one.counters(m).as_dict()
        assert batch.backlog_bytes(m, 1e6) == one.backlog_bytes(m, 1e6)


def test_a_train_drops_the_rest_of_its_group_at_a_full_queue():
    c: SharedCell[int] = SharedCell(CellConfig(stepped([1.0]), queue_limit_bytes=5000))
    c.add_member(1, seed=0)
    items = _Items(0, 12)
    a = c.push_train(1, items, [(1000, 10), (400, 2)], 0.0)
    # Five full-size datagrams fill the queue; the other five and both short ones are dropped
    # (made never), and a train whose groups do not count its items is refused before anything.
    assert (a.accepted, a.dropped_queue, items.asked) == (5, 7, [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="groups count"):
        c.push_train(1, _Items(0, 3), [(10, 2)], 0.0)
    assert c.counters(1).offered == 12
