"""Sans-IO model of one direction of a shared cell: several vehicles' links over one capacity.

The sharing model: **per-vehicle drop-tail queues served round-robin, one datagram at a time**, by
one serialiser at the cell's rate (a :class:`~common.wire.link_model.RateSchedule`, a trace x
budget). When the serialiser finishes a datagram it takes the head of the next vehicle in the ring
that has bytes queued; a vehicle whose queue was empty joins the ring at the back. With the
fragmenter's equal-size datagrams this gives every vehicle with bytes queued an equal share of the
cell's capacity at that instant (processor sharing, to within one datagram), and an idle vehicle's
share goes to the busy ones; a single busy vehicle gets the whole cell.

Per vehicle, the semantics are :class:`~common.wire.link_model.LinkModel`'s: a queue limit in bytes
(the datagrams accepted and not yet serialised, the one on the medium included; a datagram that
would exceed it is dropped at the queue, one larger than the limit as oversize); random loss on the
medium (a lost datagram uses its serialisation time and is not delivered); delivery one base delay
plus a uniform jitter in ``[0, jitter_s]`` after its last bit left, in order per vehicle. Each
vehicle's random draws come from its own seeded generator, drawn when a datagram is accepted (loss,
then jitter, as the link model does), so with one vehicle the cell is exactly that vehicle's
:class:`~common.wire.link_model.LinkPipe` (``tests/test_cell.py`` checks it).

It never touches a socket or a clock: ``push(member, item, size, now)``, ``next_deadline()``,
``pop_due(now)``, with ``now`` in seconds on the cell's axis (0 at its start, never going back).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Generic, NamedTuple, TypeVar

from common.wire.cell_book import CellBook, MemberState
from common.wire.link_model import (
    BITS_PER_BYTE,
    DropReason,
    RateSchedule,
    check_link_terms,
)

T = TypeVar("T")
_BLOCK = 256  # uniforms drawn at a time per member


@dataclass(frozen=True)
class CellConfig:
    """One direction of the cell: its capacity and each member's delay, jitter, loss and queue."""

    schedule: RateSchedule
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    queue_limit_bytes: int | None = 1_000_000  # per member
    seed: int = 0

    def __post_init__(self) -> None:
        check_link_terms(self)


@dataclass(frozen=True)
class Admission:
    """What happened to one offered datagram at the queue (delivery is known only later)."""

    member: int
    arrival_s: float
    size_bytes: int
    drop: DropReason | None = None  # QUEUE or OVERSIZE; None: queued

    @property
    def accepted(self) -> bool:
        return self.drop is None


@dataclass(frozen=True)
class TrainAdmission:
    """What happened to a train of datagrams offered at one instant (:meth:`SharedCell.push_train`)."""

    member: int
    arrival_s: float
    offered: int
    accepted: int
    dropped_queue: int = 0
    dropped_oversize: int = 0


class CellDelivery(NamedTuple, Generic[T]):
    """A datagram due at the far end, with when its serialisation started and ended (a named
    tuple, not a frozen dataclass: one is made per datagram delivered, at half the cost)."""

    member: int
    item: T
    size_bytes: int
    start_s: float
    departure_s: float
    delivery_s: float


class _Member(MemberState):
    """One vehicle's queue in the cell."""

    __slots__ = ("backlog_bytes", "draws", "waiting")

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        # (item, size, lost, jitter) accepted and not yet on the medium
        self.waiting: deque[tuple[object, int, bool, float]] = deque()
        self.backlog_bytes = 0  # waiting plus the one on the medium
        self.draws: list[float] = []  # the generator's next uniforms, drawn in blocks, reversed

    def uniform(self) -> float:
        """The generator's next uniform in [0, 1): the same stream as one ``random()`` a call
        (numpy draws a block of doubles exactly as it draws them one by one)."""
        if not self.draws:
            self.draws = self.rng.random(_BLOCK).tolist()[::-1]
        return self.draws.pop()


class SharedCell(CellBook[_Member, CellDelivery[T]], Generic[T]):
    """The cell's serialiser, its members' queues and the datagrams in flight (module docstring);
    members, clock and deliveries are kept by :class:`~common.wire.cell_book.CellBook`."""

    def __init__(self, config: CellConfig) -> None:
        super().__init__(_Member)
        self.config = config
        self._ring: deque[int] = deque()  # members with datagrams waiting, not on the medium
        # On the medium: (member, item, size, lost, jitter, start, departure), or None when idle.
        self._serving: tuple[int, object, int, bool, float, float, float] | None = None
        self._busy_until = 0.0

    def backlog_bytes(self, member: int, now: float) -> int:
        """Bytes of ``member`` accepted and not yet serialised at ``now``."""
        self._advance(now)
        return self._members[member].backlog_bytes

    @property
    def busy_until(self) -> float:
        """When the serialiser finishes the datagram on the medium (or went idle)."""
        return self._serving[6] if self._serving is not None else self._busy_until

    # -- the sans-IO interface ----------------------------------------------------------------
    def push(self, member: int, item: T, size_bytes: int, now: float) -> Admission:
        """Offer one datagram of ``member`` at ``now`` (``now`` must not go backwards)."""
        m = self._member(member)
        if size_bytes < 0:
            raise ValueError(f"datagram size must be >= 0, got {size_bytes}")
        self._advance(now)
        c = m.counters
        c.offered += 1
        c.offered_bytes += size_bytes
        limit = self.config.queue_limit_bytes
        if limit is not None and size_bytes > limit:
            return self._dropped(m, member, now, size_bytes, DropReason.OVERSIZE)
        if limit is not None and m.backlog_bytes + size_bytes > limit:
            return self._dropped(m, member, now, size_bytes, DropReason.QUEUE)
        self._accept(member, m, item, size_bytes, now)
        return Admission(member, now, size_bytes)

    def push_train(
        self, member: int, items: Sequence[T], groups: Iterable[tuple[int, int]], now: float
    ) -> TrainAdmission:
        """Offer ``len(items)`` datagrams of ``member`` at ``now``, in order: exactly what a
        :meth:`push` of each in turn does (the same queue decisions, draws, service and
        counters), but ``items[j]`` is asked for only when datagram ``j`` is accepted, and the
        dropped ones cost nothing each. ``groups`` are the datagrams' sizes, run-length encoded
        (``(size, how many)``, in order, as many in all as ``items``): with the queue's state
        unchanged between two datagrams of a group (nothing accepted), a datagram dropped at the
        queue drops the rest of its group too."""
        m = self._member(member)
        groups = list(groups)
        total = 0
        for size, n in groups:  # one pass: both checks (a train per call of a busy sender)
            if size < 0 or n < 0:
                raise ValueError(f"every group needs a size and a count >= 0, got {groups[:8]}")
            total += n
        if total != len(items):
            raise ValueError(f"the groups count {total} datagrams, the train has {len(items)}")
        self._advance(now)
        c = m.counters
        limit = self.config.queue_limit_bytes
        j = accepted = queue_drops = oversize_drops = 0
        for size, n in groups:
            end = j + n
            while j < end:
                if limit is not None and (size > limit or m.backlog_bytes + size > limit):
                    rest = end - j  # the same outcome for the rest of the group: state unchanged
                    c.offered += rest
                    c.offered_bytes += rest * size
                    reason = DropReason.OVERSIZE if size > limit else DropReason.QUEUE
                    c.dropped[reason.value] += rest
                    c.dropped_bytes[reason.value] += rest * size
                    if reason is DropReason.OVERSIZE:
                        oversize_drops += rest
                    else:
                        queue_drops += rest
                    j = end
                    break
                c.offered += 1
                c.offered_bytes += size
                self._accept(member, m, items[j], size, now)
                accepted += 1
                j += 1
                serving = self._serving
                if serving is not None and serving[6] <= now:
                    self._advance(now)  # a datagram of no duration leaves at once, as push's would
        return TrainAdmission(member, now, j, accepted, queue_drops, oversize_drops)

    def next_deadline(self) -> float | None:
        """The next time a datagram can be due: the first in flight, or the one on the medium
        ``delay_s`` after it leaves (its delivery is no sooner; a push or :meth:`pop_due` before
        then serialises up to its own time, so no wake-up is needed when it leaves)."""
        t = self._flight[0][0] if self._flight else None
        if self._serving is not None and math.isfinite(self._serving[6]):
            leaves = self._serving[6] + self.config.delay_s
            t = leaves if t is None else min(t, leaves)
        return t

    def pop_due(self, now: float) -> list[CellDelivery[T]]:
        """Every delivery due by ``now``, in delivery order (the serialiser advanced to ``now``)."""
        self._advance(now)
        return self._pop_flight(now)

    # -- the serialiser -----------------------------------------------------------------------
    def _accept(self, member: int, m: _Member, item: object, size: int, now: float) -> None:
        """Queue an accepted datagram (its loss and jitter drawn now)."""
        # Both draws every time, as the link model: the stream does not depend on the outcome.
        lost = m.uniform() < self.config.loss
        jitter = m.uniform() * self.config.jitter_s
        if not m.waiting and (self._serving is None or self._serving[0] != member):
            self._ring.append(member)
        m.waiting.append((item, size, lost, jitter))
        m.backlog_bytes += size
        c = m.counters
        c.serialised += 1
        c.serialised_bytes += size
        if self._serving is None:
            self._start_next(max(now, self._busy_until))

    def _dropped(
        self, m: _Member, member: int, now: float, size: int, reason: DropReason
    ) -> Admission:
        m.counters.dropped[reason.value] += 1
        m.counters.dropped_bytes[reason.value] += size
        return Admission(member, now, size, reason)

    def _start_next(self, start: float) -> None:
        """Put the head of the next member in the ring on the medium at ``start``."""
        if not self._ring:
            self._serving = None
            self._busy_until = start
            return
        member = self._ring.popleft()
        m = self._members[member]
        item, size, lost, jitter = m.waiting.popleft()
        if math.isinf(start):
            departure = math.inf
        else:
            departure = self.config.schedule.time_to_send_scalar(size * BITS_PER_BYTE, start)
        self._serving = (member, item, size, lost, jitter, start, departure)

    def _advance(self, now: float) -> None:
        self._tick(now)
        serving = self._serving
        if serving is None or serving[6] > now:
            return
        members, ring, flight = self._members, self._ring, self._flight
        delay = self.config.delay_s
        while serving is not None and serving[6] <= now:
            member, item, size, lost, jitter, start, departure = serving
            m = members[member]
            m.backlog_bytes -= size
            c = m.counters
            if lost:
                c.dropped[DropReason.LOSS.value] += 1
                c.dropped_bytes[DropReason.LOSS.value] += size
            else:
                delivery = max(departure + delay + jitter, m.last_delivery)
                m.last_delivery = delivery
                c.delivered += 1
                c.delivered_bytes += size
                d = CellDelivery(member, item, size, start, departure, delivery)  # type: ignore[arg-type]
                heapq.heappush(flight, (delivery, self._order, d))
                self._order += 1
            if m.waiting:
                ring.append(member)
            self._start_next(departure)
            serving = self._serving
