"""Quoting untrusted values in error messages, bounded in length and in depth.

``repr`` of a decoded msgpack value is neither: a header can nest lists about 1000 deep (``repr``
then raises ``RecursionError``) or hold a string of 64 KiB. :func:`quote` walks at most
``max_depth`` levels and ``max_items`` entries per container, shortens long strings and bytes
and huge integers, and cuts the result to ``max_chars``; it never raises.
"""

from __future__ import annotations

from typing import Any

MAX_CHARS = 80
MAX_DEPTH = 3
MAX_ITEMS = 6
_MAX_SCALAR_CHARS = 32
_MAX_INT_BITS = 96


def quote(
    value: Any,
    *,
    max_chars: int = MAX_CHARS,
    max_depth: int = MAX_DEPTH,
    max_items: int = MAX_ITEMS,
) -> str:
    """A short, printable rendering of ``value`` for an error message."""
    try:
        text = _render(value, max_depth, max_items)
    except Exception as exc:  # a value we cannot render still gets a bounded message
        text = f"<{type(value).__name__}: unrenderable ({type(exc).__name__})>"
    if len(text) > max_chars:
        text = f"{text[: max_chars - 3]}..."
    return text


def _render(value: Any, depth: int, items: int) -> str:
    if isinstance(value, (list, tuple, dict)):
        if depth <= 0:
            return f"<{type(value).__name__} of {len(value)}>"
        if isinstance(value, dict):
            parts = [
                f"{_render(k, 0, items)}: {_render(v, depth - 1, items)}"
                for k, v in _first(value.items(), items)
            ]
            open_, close = "{", "}"
        else:
            parts = [_render(v, depth - 1, items) for v in _first(value, items)]
            open_, close = ("[", "]") if isinstance(value, list) else ("(", ")")
        if len(value) > items:
            parts.append(f"... {len(value) - items} more")
        return open_ + ", ".join(parts) + close
    if isinstance(value, bool) or value is None or isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        bits = value.bit_length()
        return repr(value) if bits <= _MAX_INT_BITS else f"<int of {bits} bits>"
    if isinstance(value, (str, bytes, bytearray)):
        if len(value) <= _MAX_SCALAR_CHARS:
            return repr(value)
        unit = "characters" if isinstance(value, str) else "bytes"
        return f"{value[:_MAX_SCALAR_CHARS]!r}... ({len(value)} {unit})"
    return f"<{type(value).__name__}>"


def _first(iterable, n: int) -> list:
    out = []
    for x in iterable:
        if len(out) == n:
            break
        out.append(x)
    return out
