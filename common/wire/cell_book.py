"""The bookkeeping both shared-cell models keep alike: the packet-level
:class:`~common.wire.cell.SharedCell` and the flow-level :class:`~common.wire.flow_cell.FlowCell`.

:class:`CellBook` holds the members (each a :class:`MemberState`: its seeded generator of loss and
jitter draws, its counters, its latest delivery and the bytes handed out), the cell's clock (which
never goes back) and the deliveries in flight, popped in delivery order. How the cell serves its
queues is each model's own. Sans-IO: no socket, no clock.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

import numpy as np

from common.wire.link_model import LinkCounters


class MemberState:
    """What a cell keeps for every member, whatever its model; a model's member adds its queue."""

    __slots__ = ("counters", "last_delivery", "popped_bytes", "rng")

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.last_delivery = 0.0  # deliveries stay in order per member
        self.counters = LinkCounters()
        self.popped_bytes = 0


class Delivery(Protocol):
    """What the book needs of a delivery: whose it is and its bytes."""

    @property
    def member(self) -> int: ...

    @property
    def size_bytes(self) -> int: ...


M = TypeVar("M", bound=MemberState)
D = TypeVar("D", bound=Delivery)


class CellBook(Generic[M, D]):
    """The members (made by ``new_member(seed)``), the clock and the deliveries in flight, as
    ``(delivery time, order, delivery)`` on a heap; ``_order`` breaks ties in the order pushed."""

    def __init__(self, new_member: Callable[[int], M]) -> None:
        self._new_member = new_member
        self._members: dict[int, M] = {}
        self._last_now = 0.0
        self._flight: list[tuple[float, int, D]] = []
        self._order = 0

    # -- members ------------------------------------------------------------------------------
    def add_member(self, member: int, seed: int) -> None:
        """Register a vehicle with the seed of its loss and jitter draws."""
        if member in self._members:
            raise ValueError(f"member {member} is already in the cell")
        self._members[member] = self._new_member(seed)

    def counters(self, member: int) -> LinkCounters:
        return self._members[member].counters

    def delivered_bytes(self, member: int) -> int:
        """Bytes of ``member`` handed out by ``pop_due`` so far."""
        return self._members[member].popped_bytes

    def _member(self, member: int) -> M:
        """The member offering a datagram (a ValueError for one not in the cell)."""
        m = self._members.get(member)
        if m is None:
            raise ValueError(f"member {member} is not in the cell")
        return m

    # -- the clock and the deliveries ---------------------------------------------------------
    @property
    def now(self) -> float:
        """The latest time the cell was given (its clock never goes back)."""
        return self._last_now

    def in_flight(self) -> int:
        """Deliveries scheduled and not yet popped."""
        return len(self._flight)

    def _tick(self, now: float) -> None:
        """Move the clock to ``now``: never back, never before the cell's start (0)."""
        if now < self._last_now:
            raise ValueError(f"time went backwards: {now} after {self._last_now}")
        if now < 0:
            raise ValueError(f"cell time must be >= 0, got {now}")
        self._last_now = now

    def _pop_flight(self, now: float) -> list[D]:
        """Every delivery due by ``now``, in delivery order, counted to its member."""
        out: list[D] = []
        flight, members = self._flight, self._members
        while flight and flight[0][0] <= now:
            d = heapq.heappop(flight)[2]
            members[d.member].popped_bytes += d.size_bytes
            out.append(d)
        return out
