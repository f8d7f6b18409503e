"""The bookkeeping the packet-level and flow-level cells share (common/wire/cell_book.py): the
same members, clock and delivery order, with the same errors, in both models."""

from __future__ import annotations

import pytest

from common.wire.cell import CellConfig, SharedCell
from common.wire.cell_book import CellBook, MemberState
from common.wire.flow_cell import FlowCell
from common.wire.link_model import RateSchedule

CELLS = [SharedCell, FlowCell]


def _cell(cls):
    cell = cls(CellConfig(RateSchedule.fixed(8.0), delay_s=0.01))
    cell.add_member(1, 11)
    cell.add_member(2, 12)
    return cell


@pytest.mark.parametrize("cls", CELLS)
def test_both_cells_keep_their_members_clock_and_deliveries_in_one_book(cls):
    cell = _cell(cls)
    assert isinstance(cell, CellBook)
    with pytest.raises(ValueError, match="member 1 is already in the cell"):
        cell.add_member(1, 99)
    with pytest.raises(ValueError, match="member 3 is not in the cell"):
        cell.push(3, "x", 100, 0.0)
    with pytest.raises(ValueError, match="member 3 is not in the cell"):
        cell.push_train(3, ["x"], [(100, 1)], 0.0)
    cell.push_train(1, ["a", "b"], [(1000, 2)], 0.5)
    cell.push_train(2, ["c"], [(1000, 1)], 0.5)
    assert cell.now == 0.5
    with pytest.raises(ValueError, match=r"time went backwards: 0\.4 after 0\.5"):
        cell.pop_due(0.4)
    got = cell.pop_due(10.0)
    assert cell.now == 10.0 and cell.in_flight() == 0
    sizes = {m: cell.delivered_bytes(m) for m in (1, 2)}
    assert sizes == {1: 2000, 2: 1000}  # every delivery popped is counted to its member
    assert sum(d.size_bytes for d in got) == 3000
    assert cell.counters(1).delivered == 2 and cell.counters(2).delivered == 1


@pytest.mark.parametrize("cls", CELLS)
def test_a_cells_clock_starts_at_zero(cls):
    with pytest.raises(ValueError, match=r"time went backwards: -1\.0 after 0\.0"):
        _cell(cls).pop_due(-1.0)


def test_a_member_keeps_slots_only():
    m = MemberState(3)
    with pytest.raises(AttributeError):
        m.anything = 1  # type: ignore[attr-defined]
    assert (m.last_delivery, m.popped_bytes, m.counters.delivered) == (0.0, 0, 0)
