"""Which frame the cloud processes next (sans-IO): bounded per-vehicle queues served round-robin.

A vehicle's queue holds at most ``depth`` frames; a new frame pushes out the vehicle's oldest
(*superseded*: a newer perception frame is worth more), so a vehicle sending faster than the cloud
computes only ever delays itself. Vehicles with waiting frames take turns, one frame each, so one
busy or malicious vehicle cannot starve the others. A frame is *stale* from ``max_wait_s`` after
its last fragment arrived: it is handed back instead of run (by :meth:`FairQueue.pop` or
:meth:`FairQueue.expire`, at :meth:`FairQueue.next_deadline`), as its vehicle's deadline has passed
and computing it would only delay the next.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Job:
    """A reassembled frame waiting for the model."""

    vehicle_id: int
    seq: int
    data: bytes
    first_arrival: float
    last_arrival: float
    fragments: int
    addr: Any  # where the reply goes (a UDP address, or None for the configured peer)


class FairQueue:
    def __init__(self, depth: int = 2, max_wait_s: float = 1.0) -> None:
        if depth < 1 or not max_wait_s > 0:
            raise ValueError("depth must be >= 1 and max_wait_s > 0")
        self.depth = depth
        self.max_wait_s = max_wait_s
        self._queues: OrderedDict[int, deque[Job]] = OrderedDict()

    def __len__(self) -> int:
        return sum(len(q) for q in self._queues.values())

    def __bool__(self) -> bool:
        return bool(self._queues)  # a vehicle's queue is dropped when it empties

    def waiting(self, vehicle_id: int) -> int:
        q = self._queues.get(vehicle_id)
        return len(q) if q else 0

    def deadline(self, job: Job) -> float:
        """When ``job`` becomes stale."""
        return job.last_arrival + self.max_wait_s

    def next_deadline(self) -> float | None:
        """When the next waiting frame becomes stale (None: nothing waits)."""
        return min((self.deadline(j) for q in self._queues.values() for j in q), default=None)

    def push(self, job: Job) -> list[Job]:
        """Queue ``job``; returns the frames it superseded (the vehicle's oldest, if full)."""
        q = self._queues.setdefault(job.vehicle_id, deque())
        out = []
        while len(q) >= self.depth:
            out.append(q.popleft())
        q.append(job)
        return out

    def expire(self, now: float) -> list[Job]:
        """Take out and return the frames stale at ``now`` (at or after their deadline)."""
        stale: list[Job] = []
        for vid in list(self._queues):
            q = self._queues[vid]
            if any(self.deadline(j) <= now for j in q):
                stale.extend(j for j in q if self.deadline(j) <= now)
                q = deque(j for j in q if self.deadline(j) > now)
                self._queues[vid] = q
            if not q:
                del self._queues[vid]
        return stale

    def pop(self, now: float) -> tuple[Job | None, list[Job]]:
        """The next frame to run (round-robin over vehicles) and the stale frames dropped."""
        stale = self.expire(now)
        if not self._queues:
            return None, stale
        vid, q = next(iter(self._queues.items()))
        job = q.popleft()
        del self._queues[vid]
        if q:
            self._queues[vid] = q  # to the back of the round
        return job, stale

    def remove(self, vehicle_id: int) -> list[Job]:
        q = self._queues.pop(vehicle_id, None)
        return list(q) if q else []
