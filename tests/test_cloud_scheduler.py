"""The cloud's per-vehicle queues: bounded, round-robin, stale frames handed back."""

from __future__ import annotations

import pytest

from cloud.scheduler import FairQueue, Job


def job(vid: int, seq: int, t: float) -> Job:
    return Job(vid, seq, b"x", t, t, 1, None)


def test_a_flooding_vehicle_cannot_starve_another_or_grow_its_queue():
    q = FairQueue(depth=2, max_wait_s=10.0)
    superseded = []
    for s in range(100):  # vehicle 1 floods
        superseded += q.push(job(1, s, 0.0))
    q.push(job(2, 0, 0.0))
    assert q.waiting(1) == 2 and len(q) == 3
    assert [j.seq for j in superseded] == list(range(98))  # its oldest frames, counted
    order = [q.pop(0.1)[0] for _ in range(3)]
    assert [(j.vehicle_id, j.seq) for j in order] == [(1, 98), (2, 0), (1, 99)]
    assert q.pop(0.1) == (None, [])


def test_stale_frames_are_handed_back_not_run():
    q = FairQueue(depth=4, max_wait_s=0.5)
    q.push(job(1, 0, 0.0))
    q.push(job(1, 1, 0.4))
    nxt, stale = q.pop(0.6)
    assert [j.seq for j in stale] == [0] and nxt.seq == 1


def test_round_robin_over_three_vehicles_and_removal():
    q = FairQueue(depth=3, max_wait_s=10.0)
    for s in range(3):
        for v in (1, 2, 3):
            q.push(job(v, s, 0.0))
    firsts = [q.pop(0.0)[0].vehicle_id for _ in range(6)]
    assert firsts == [1, 2, 3, 1, 2, 3]
    assert [j.seq for j in q.remove(2)] == [2] and len(q) == 2
    with pytest.raises(ValueError):
        FairQueue(depth=0)


def test_frames_are_stale_from_their_deadline_and_the_next_deadline_is_known():
    q = FairQueue(depth=3, max_wait_s=0.5)
    assert q.next_deadline() is None
    q.push(job(1, 0, 0.3))
    q.push(job(1, 1, 0.1))  # completed out of order: not at the head, still due first
    q.push(job(2, 0, 0.2))
    assert q.next_deadline() == 0.1 + 0.5
    assert q.expire(0.59) == []
    assert [(j.vehicle_id, j.seq) for j in q.expire(0.1 + 0.5)] == [(1, 1)]
    assert q.next_deadline() == 0.2 + 0.5 and q.waiting(1) == 1
    nxt, stale = q.pop(0.8)
    assert nxt is None and [(j.vehicle_id, j.seq) for j in stale] == [(1, 0), (2, 0)]
    assert len(q) == 0 and q.next_deadline() is None


def test_the_queue_is_true_exactly_while_a_frame_waits():
    q = FairQueue(depth=2, max_wait_s=1.0)
    assert not q and len(q) == 0
    q.push(job(1, 1, 0.0))
    q.push(job(2, 1, 0.5))
    assert q and len(q) == 2
    assert q.pop(0.6)[0] is not None and q and len(q) == 1
    assert q.expire(1.5) and not q and len(q) == 0  # vehicle 2's frame went stale
    q.push(job(3, 1, 2.0))
    assert q.remove(3) and not q
