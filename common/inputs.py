"""Files an operator hands over (key files, profiles, detections, run folders, traces): read
bounded and parsed strictly, every failure one :class:`InputFileError` naming the file.

- :func:`read_bytes` opens without blocking and without following a FIFO's writer (``O_NONBLOCK``),
  takes only a regular file (a FIFO, a device or a folder is refused at once instead of hanging
  the node), and refuses one larger than ``max_bytes``.
- :func:`parse_json` refuses what :func:`json.loads` would take or crash on: nesting deeper than
  :data:`MAX_JSON_DEPTH` (the decoder's recursion would raise ``RecursionError``, which is no
  ``ValueError``), ``NaN``/``Infinity`` unless allowed (they are no JSON), and repeated keys in
  one object (the last would silently win). Error messages quote the file's content only bounded.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

#: The largest operator file read by default (a profile, a key file, a summary).
MAX_INPUT_BYTES = 64 << 20
#: JSON nested deeper than this is refused before it is decoded.
MAX_JSON_DEPTH = 200
_SCAN_CHARS = 4 << 20


class InputFileError(ValueError):
    """An operator's file could not be read or parsed; the message names it."""


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def read_bytes(path: str | Path, max_bytes: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of the regular file at ``path`` (at most ``max_bytes``)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read: {_reason(exc)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "is a directory" if stat.S_ISDIR(st.st_mode) else "is not a regular file"
            raise InputFileError(f"{path}: {kind} (a FIFO, device or folder is not read)")
        if st.st_size > max_bytes:
            raise InputFileError(f"{path}: {st.st_size} bytes, more than the {max_bytes} read")
        chunks, left = [], max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        if left <= 0:
            raise InputFileError(f"{path}: more than the {max_bytes} bytes read")
        return b"".join(chunks)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read: {_reason(exc)}") from None
    finally:
        os.close(fd)


def read_text(path: str | Path, max_bytes: int = MAX_INPUT_BYTES) -> str:
    """:func:`read_bytes` decoded as UTF-8."""
    data = read_bytes(path, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(
            f"{path}: not a text file ({exc.reason} at byte {exc.start})"
        ) from None


def json_depth_exceeds(text: str, limit: int = MAX_JSON_DEPTH) -> bool:
    """Whether ``text`` nests brackets deeper than ``limit`` (strings skipped)."""
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return True
        elif ch in "]}":
            depth -= 1
    return False


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"key {k[:40]!r} appears twice in one object")
        out[k] = v
    return out


def parse_json(
    text: str, source: str, *, allow_nan: bool = False, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """``text`` as JSON, strictly (see the module docstring); ``InputFileError`` naming
    ``source``."""
    # The scan costs a pass in Python: large files rely on the decoder's own recursion limit.
    if len(text) <= _SCAN_CHARS and json_depth_exceeds(text, max_depth):
        raise InputFileError(f"{source}: JSON nested deeper than {max_depth} levels")
    try:
        return json.loads(
            text,
            object_pairs_hook=_unique,
            **({} if allow_nan else {"parse_constant": _no_constant}),
        )
    except json.JSONDecodeError as exc:
        raise InputFileError(
            f"{source}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}"
        ) from None
    except RecursionError:
        raise InputFileError(f"{source}: JSON nested too deep") from None
    except ValueError as exc:
        raise InputFileError(f"{source}: not valid JSON: {str(exc)[:80]}") from None


def load_json(
    path: str | Path, *, max_bytes: int = MAX_INPUT_BYTES, allow_nan: bool = False
) -> Any:
    """The JSON in the regular file at ``path`` (:func:`read_text`, :func:`parse_json`)."""
    return parse_json(read_text(path, max_bytes), str(path), allow_nan=allow_nan)
