"""Sans-IO flow-level model of one direction of a shared cell: trains as fluid flows.

The packet-level cell (:mod:`common.wire.cell`) serialises one datagram at a time, round-robin
over the vehicles' queues; its cost grows with the cell's capacity (one event per datagram). This
model keeps its interface (``add_member``, ``push_train``, ``next_deadline``, ``pop_due``, the
same :class:`~common.wire.cell.CellConfig` and :class:`~common.wire.link_model.LinkCounters`) and
its sharing, but moves fluid:

- **Processor sharing.** The vehicles with bytes queued (*backlogged*) share the cell's rate (the
  schedule: a trace x budget) equally, an idle vehicle's share going to the busy ones, as the
  round-robin does to within one datagram. The service is tracked as a virtual time ``V`` (bits
  served to each backlogged vehicle since the start; it grows at ``rate / backlogged``), the way
  generalised processor sharing is analysed: a train's start and finish tags are values of ``V``,
  and the time ``V`` reaches a tag is exact over the schedule's segments
  (:meth:`~common.wire.link_model.RateSchedule.time_to_send_scalar` of the bits left times the
  backlogged count).
- **Drop-tail queue in bytes**, per vehicle: the bytes accepted and not yet served; a train
  offered at one instant is cut where the limit is reached, group by group of equal-size
  datagrams, as the packet-level :meth:`~common.wire.cell.SharedCell.push_train` decides it.
- **Loss per train**, from the per-datagram rate: the number of a train's accepted datagrams lost
  on the medium is binomial (``accepted``, ``loss``), at positions drawn uniformly; jitter is one
  uniform draw for the train's first datagram and one for its last.
- **Events per train**: a train (one :class:`~common.wire.fragments.FragmentRun`, or any sequence
  of items) costs a handful of events (its first datagram leaving, its last leaving, its
  delivery), whatever its datagram count. A delivery is a :class:`TrainDelivery`: the train's
  received datagrams (indices into its items), when its first datagram arrived and when its last
  did (one base delay plus jitter after each left, in order per vehicle).

What it leaves out, against the packet level: the interleaving of datagrams within a round (a
train's datagrams other than its first and last have no own departure times, and its receiver
gets them together at the last one's arrival); the sub-datagram granularity of the round-robin
(a vehicle's share is exact, not "to within a datagram"); which datagrams are lost is drawn per
train, not per datagram in arrival order (the same rate, not the same stream: runs of the two
models are equal in distribution, not draw for draw); per-datagram reordering by jitter (none
here either way: delivery is in order per vehicle).

It never touches a socket or a clock: ``now`` is seconds on the cell's axis (0 at its start,
never going back).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from common.wire.cell import Admission, CellConfig, TrainAdmission
from common.wire.cell_book import CellBook, MemberState
from common.wire.fragments import FragmentRun
from common.wire.link_model import BITS_PER_BYTE, DropReason

T = TypeVar("T")
_QUEUE, _OVERSIZE, _LOSS = DropReason.QUEUE.value, DropReason.OVERSIZE.value, DropReason.LOSS.value

#: The sharing model, as the run's files state it.
FLOW_SHARING_MODEL = (
    "flow level: fragment trains as fluid flows, processor sharing of the cell's rate among the "
    "vehicles with bytes queued, per-vehicle drop-tail queues in bytes, loss drawn per train "
    "from the per-datagram rate; events per train, not per datagram"
)


@dataclass(frozen=True)
class TrainDelivery(Generic[T]):
    """A train's datagrams that reached the far end: ``items[i]`` for ``i`` in :meth:`indices`."""

    member: int
    items: Sequence[T]
    accepted: tuple[tuple[int, int], ...]  # index ranges [a, b) accepted at the queue
    lost: frozenset[int]  # indices lost on the medium
    size_bytes: int  # bytes of the received datagrams
    received: int
    first_arrival_s: float  # the first received datagram's arrival
    delivery_s: float  # the last one's

    def indices(self) -> Iterator[int]:
        """The received datagrams' indices into ``items``, in order."""
        lost = self.lost
        for a, b in self.accepted:
            for i in range(a, b):
                if i not in lost:
                    yield i


class _Train:
    __slots__ = (
        "accepted",
        "finish_tag",
        "first_departure",
        "first_tag",
        "items",
        "jitter",
        "lost",
        "nbytes",
        "received",
        "received_bytes",
    )  # fmt: skip

    def __init__(self, items, accepted, nbytes, lost, received, received_bytes, jitter) -> None:
        self.items = items
        self.accepted = accepted
        self.nbytes = nbytes  # accepted bytes (what the queue holds until served)
        self.lost = lost
        self.received = received
        self.received_bytes = received_bytes
        self.jitter = jitter  # (first, last)
        self.first_tag = 0.0
        self.finish_tag = 0.0
        self.first_departure: float | None = None


class _Member(MemberState):
    __slots__ = ("last_tag", "trains")

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.trains: deque[_Train] = deque()  # accepted, not yet fully served
        self.last_tag = 0.0  # the finish tag of its last train


class FlowCell(CellBook[_Member, TrainDelivery[T]], Generic[T]):
    """The cell's fluid server, its members' queues and the trains in flight (module docstring);
    members, clock and deliveries are kept by :class:`~common.wire.cell_book.CellBook` (there,
    ``_order`` orders the tags too)."""

    def __init__(self, config: CellConfig) -> None:
        super().__init__(_Member)
        self.config = config
        self._v = 0.0  # virtual time: bits served to each backlogged member
        self._t = 0.0  # the time of _v
        self._active = 0  # backlogged members
        self._cached: float | None = None  # _next_crossing's answer (None: to compute)
        self._tags: list[tuple[float, int, int]] = []  # (tag, order, member): each head's next

    def backlog_bytes(self, member: int, now: float) -> int:
        """Bytes of ``member`` accepted and not yet served at ``now`` (rounded up)."""
        self._advance(now)
        self._sync(now)
        return self._backlog(self._members[member])

    # -- the sans-IO interface ----------------------------------------------------------------
    def push(self, member: int, item: T, size_bytes: int, now: float) -> Admission:
        """Offer one datagram: a train of one."""
        a = self.push_train(member, [item], [(size_bytes, 1)], now)
        drop = None
        if a.dropped_oversize:
            drop = DropReason.OVERSIZE
        elif a.dropped_queue:
            drop = DropReason.QUEUE
        return Admission(member, now, size_bytes, drop)

    def push_train(
        self, member: int, items: Sequence[T], groups: Iterable[tuple[int, int]], now: float
    ) -> TrainAdmission:
        """Offer ``len(items)`` datagrams of ``member`` at ``now``, their sizes run-length
        encoded in ``groups`` (``(size, how many)``, in order): the queue accepts, group by group,
        as many as fit under its limit (the rest of a group that does not fit is dropped, as the
        packet-level cell drops it); the accepted ones join the member's queue as one train."""
        m = self._member(member)
        if not isinstance(groups, list):
            groups = list(groups)
        total = offered_bytes = 0
        for size, n in groups:  # one pass: both checks and the offered bytes
            if size < 0 or n < 0:
                raise ValueError(f"every group needs a size and a count >= 0, got {groups[:8]}")
            total += n
            offered_bytes += size * n
        if total != len(items):
            raise ValueError(f"the groups count {total} datagrams, the train has {len(items)}")
        self._advance(now)
        self._sync(now)
        c = m.counters
        limit = self.config.queue_limit_bytes
        room = None if limit is None else limit - self._backlog(m)
        accepted: list[tuple[int, int]] = []
        j = n_acc = acc_bytes = queue_drops = oversize_drops = 0
        first_size = 0
        for size, n in groups:
            if room is None or size == 0:
                k = n
            elif size > limit:  # type: ignore[operator]
                k = 0
            else:
                k = min(n, max(0, (room - acc_bytes) // size))
            if k:
                if accepted and accepted[-1][1] == j:
                    accepted[-1] = (accepted[-1][0], j + k)
                else:
                    if not accepted:
                        first_size = size
                    accepted.append((j, j + k))
                n_acc += k
                acc_bytes += k * size
            rest = n - k
            if rest:
                if size > limit:  # type: ignore[operator]
                    c.dropped[_OVERSIZE] += rest
                    c.dropped_bytes[_OVERSIZE] += rest * size
                    oversize_drops += rest
                else:
                    c.dropped[_QUEUE] += rest
                    c.dropped_bytes[_QUEUE] += rest * size
                    queue_drops += rest
            j += n
        c.offered += total
        c.offered_bytes += offered_bytes
        if n_acc:
            c.serialised += n_acc
            c.serialised_bytes += acc_bytes
            self._enqueue(member, m, items, groups, tuple(accepted), n_acc, acc_bytes, first_size)
        return TrainAdmission(member, now, total, n_acc, queue_drops, oversize_drops)

    def next_deadline(self) -> float | None:
        """The next time a train can be due: the first in flight, or the next train to finish
        leaving plus the base delay (no delivery is sooner; a push or :meth:`pop_due` before then
        serves up to its own time)."""
        t = self._flight[0][0] if self._flight else None
        cross = self._next_crossing()
        if cross is not None and math.isfinite(cross):
            leaves = cross + self.config.delay_s
            t = leaves if t is None else min(t, leaves)
        return t

    def pop_due(self, now: float) -> list[TrainDelivery[T]]:
        """Every train due by ``now``, in delivery order (the server advanced to ``now``)."""
        self._advance(now)
        return self._pop_flight(now)

    # -- the fluid server ---------------------------------------------------------------------
    def _backlog(self, m: _Member) -> int:
        if not m.trains:
            return 0
        return math.ceil(max(0.0, m.last_tag - self._v) / BITS_PER_BYTE - 1e-9)

    def _enqueue(self, member, m, items, groups, accepted, n_acc, acc_bytes, first_size) -> None:
        cfg = self.config
        lost: frozenset[int] = frozenset()
        received, received_bytes = n_acc, acc_bytes
        if cfg.loss > 0:
            k = int(m.rng.binomial(n_acc, cfg.loss))
            if k:
                flat = [i for a, b in accepted for i in range(a, b)]
                picks = m.rng.choice(len(flat), size=k, replace=False)
                lost = frozenset(flat[int(p)] for p in picks)
                received = n_acc - k
                received_bytes = acc_bytes - sum(_size_of(groups, i) for i in lost)
        jitter = (0.0, 0.0)
        if cfg.jitter_s > 0:
            u = m.rng.random(2)
            jitter = (float(u[0]) * cfg.jitter_s, float(u[1]) * cfg.jitter_s)
        if m.trains and _continues(m.trains[-1].items, items):
            self._extend(
                m, m.trains[-1], items, accepted, acc_bytes, lost, received, received_bytes
            )
            return
        tr = _Train(items, accepted, acc_bytes, lost, received, received_bytes, jitter)
        start = max(self._v, m.last_tag) if m.trains else self._v
        tr.first_tag = start + first_size * BITS_PER_BYTE
        tr.finish_tag = start + acc_bytes * BITS_PER_BYTE
        m.last_tag = tr.finish_tag
        m.trains.append(tr)
        if len(m.trains) == 1:
            self._active += 1
            self._file(member, tr.first_tag)

    @staticmethod
    def _extend(m, tr, items, accepted, acc_bytes, lost, received, received_bytes) -> None:
        """The member's last train, still queued, grows by the next run of its message."""
        off = len(tr.items)
        tr.items = tr.items.part(tr.items.start, items.stop)
        tr.accepted = tr.accepted + tuple((a + off, b + off) for a, b in accepted)
        tr.lost = tr.lost | frozenset(i + off for i in lost) if lost else tr.lost
        tr.nbytes += acc_bytes
        tr.received += received
        tr.received_bytes += received_bytes
        tr.finish_tag += acc_bytes * BITS_PER_BYTE
        m.last_tag = tr.finish_tag

    def _file(self, member: int, tag: float) -> None:
        heapq.heappush(self._tags, (tag, self._order, member))
        self._order += 1
        self._cached = None

    def _crossing(self, tag: float) -> float:
        """When the virtual time reaches ``tag`` (at the current backlogged count)."""
        if tag <= self._v:
            return self._t
        return self.config.schedule.time_to_send_scalar((tag - self._v) * self._active, self._t)

    def _next_crossing(self) -> float | None:
        """When the head tag is reached (None: nothing queued); kept until the state changes."""
        if self._cached is None:
            if not self._tags:
                return None
            self._cached = self._crossing(self._tags[0][0])
        return self._cached

    def _advance(self, now: float) -> None:
        """Serve every tag reached by ``now``. The virtual time stays at its last tag (the
        crossings are computed from there); :meth:`_sync` brings it to ``now``."""
        self._tick(now)
        tags, members = self._tags, self._members
        while tags:
            t = self._next_crossing()
            if t is None or t > now:
                break
            tag, _, member = heapq.heappop(tags)
            self._v = max(self._v, tag)
            self._t = max(self._t, t)
            self._cached = None
            self._cross(member, members[member], tag, self._t)

    def _sync(self, now: float) -> None:
        """The virtual time at ``now`` (after :meth:`_advance`: no tag is reached before)."""
        if self._active and now > self._t:
            self._v += self.config.schedule.bits_between_scalar(self._t, now) / self._active
        self._t = max(self._t, now)
        self._cached = None

    def _cross(self, member: int, m: _Member, tag: float, t: float) -> None:
        """The head train of ``member`` reached ``tag``, its next, at ``t``."""
        tr = m.trains[0]
        if tr.first_departure is None:
            tr.first_departure = t
            if tr.finish_tag > tr.first_tag:
                self._file(member, tr.finish_tag)
                return
        elif tag < tr.finish_tag:  # the train grew since its finish was filed
            self._file(member, tr.finish_tag)
            return
        m.trains.popleft()
        self._deliver(member, m, tr, t)
        if m.trains:
            self._file(member, m.trains[0].first_tag)
        else:
            self._active -= 1

    def _deliver(self, member: int, m: _Member, tr: _Train, departure: float) -> None:
        c = m.counters
        lost = len(tr.lost)
        if lost:
            c.dropped[_LOSS] += lost
            c.dropped_bytes[_LOSS] += tr.nbytes - tr.received_bytes
        if not tr.received:
            return
        delay = self.config.delay_s
        assert tr.first_departure is not None
        first = max(tr.first_departure + delay + tr.jitter[0], m.last_delivery)
        last = max(departure + delay + tr.jitter[1], first)
        m.last_delivery = last
        c.delivered += tr.received
        c.delivered_bytes += tr.received_bytes
        d = TrainDelivery(
            member, tr.items, tr.accepted, tr.lost, tr.received_bytes, tr.received, first, last
        )
        heapq.heappush(self._flight, (last, self._order, d))
        self._order += 1


def _continues(last: object, items: object) -> bool:
    """Whether ``items`` are the next datagrams of the message ``last`` holds (both
    :class:`~common.wire.fragments.FragmentRun`, of one frame's bytes)."""
    return (
        isinstance(last, FragmentRun)
        and isinstance(items, FragmentRun)
        and last.view is items.view
        and last.seq == items.seq
        and last.stop == items.start
    )


def _size_of(groups: list[tuple[int, int]], i: int) -> int:
    """The size of datagram ``i`` of a train whose sizes are ``groups`` (run-length encoded)."""
    for size, n in groups:
        if i < n:
            return size
        i -= n
    raise IndexError(i)
