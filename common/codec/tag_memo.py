"""Tags already computed, handed from the frame's maker to its verifier in one process.

The simulator runs a vehicle's engine and the cloud's decoder in one process: the engine makes a
frame's HMAC-SHA256 tag with the vehicle's key, and the decoder computes the same HMAC over the
same bytes with the same key to verify it. A :class:`TagMemo` lets the second computation be the
first's result, and only where it must be equal: an entry is found by the very ``bytes`` object
it covers (immutable: the same object holds the same bytes), and used only for the same key and
the same covered length; anything else (another object, even of equal bytes; another key; an
entry evicted) is a miss, and the decoder computes the tag as it always does. The decoder still
compares the frame's carried tag with the expected one, so a frame whose tag is wrong is
refused exactly as without the memo.

Bounded: at most ``capacity`` entries (oldest evicted first), each removed when it is used (a
frame is verified once).
"""

from __future__ import annotations

import hmac

#: Entries held at most by default (frames made and not yet verified).
DEFAULT_CAPACITY = 256


class TagMemo:
    """HMAC tags by the bytes object they cover (see the module docstring)."""

    __slots__ = ("_capacity", "_entries", "hits", "misses")

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"a tag memo holds at least one entry, got {capacity}")
        self._capacity = capacity
        # id(data) -> (data, key, covered length, tag); ``data`` held so its id is not reused.
        self._entries: dict[int, tuple[bytes, bytes, int, bytes]] = {}
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def remember(self, data: bytes, covered: int, key: bytes, tag: bytes) -> None:
        """``tag`` is HMAC-SHA256 with ``key`` over ``data[:covered]``."""
        entries = self._entries
        if len(entries) >= self._capacity:
            del entries[next(iter(entries))]
        entries[id(data)] = (data, key, covered, tag)

    def take(self, data: object, covered: int, key: bytes) -> bytes | None:
        """The remembered tag of ``data[:covered]`` with ``key`` (removed), or None."""
        entry = self._entries.get(id(data))
        if entry is None or entry[0] is not data:
            self.misses += 1
            return None
        del self._entries[id(data)]
        if entry[2] != covered or not hmac.compare_digest(entry[1], key):
            self.misses += 1
            return None
        self.hits += 1
        return entry[3]
