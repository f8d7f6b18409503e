"""A run's live progress: one status line, updated as frames end.

- :class:`ProgressTracker` folds telemetry lines (:func:`vehicle.summary.telemetry_line`) into a
  :class:`ProgressSnapshot`: frames, delivered, violations, lost, the current configuration, the
  estimated and true bandwidth, the last end-to-end latency against the bound, time left.
- :func:`render_status` is a pure function of a snapshot and a width (testable without a
  terminal): the line, the least important parts dropped first until it fits.
- :class:`ProgressPrinter` shows it: on a terminal, a carriage-return line rewritten at most every
  ``live_interval_s``; when the output is not a terminal or ``CI`` is set, a plain line every
  ``plain_interval_s`` (5 s).
- :class:`TelemetryTail` reads the lines a running vehicle appends to ``telemetry.jsonl`` (the
  vehicle flushes one per frame), so ``bevsplit demo`` shows the progress of its vehicle child
  process without a socket.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

#: Plain lines (not a terminal, or CI) come this often.
PLAIN_INTERVAL_S = 5.0
#: A terminal's line is rewritten at most this often.
LIVE_INTERVAL_S = 0.25
#: The most a :class:`TelemetryTail` reads per call; a longer line than this is skipped.
MAX_TAIL_BYTES = 4 << 20


@dataclass(frozen=True)
class ProgressSnapshot:
    """What the status line shows; ``None`` where nothing is known yet."""

    frames: int = 0
    delivered: int = 0
    violations: int = 0
    lost: int = 0
    config: str | None = None
    bw_estimate_mbps: float | None = None
    bw_true_mbps: float | None = None
    last_e2e_ms: float | None = None
    lat_max_ms: float | None = None
    elapsed_s: float = 0.0
    duration_s: float | None = None
    note: str | None = None  # e.g. "warming up"
    nds_window: float | None = None  # in-time NDS against ground truth over the last frames
    nds_label: str = "accuracy"  # what nds_window is: "NDS on the bevsplit world", ...

    @property
    def time_left_s(self) -> float | None:
        if self.duration_s is None:
            return None
        return max(0.0, self.duration_s - self.elapsed_s)


def _mbps(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


#: What the status line's parts are; printed once before the first line.
LEGEND = (
    "progress: counts | config | last e2e/lat_max | accuracy (last 20, in time) | uplink est/true "
    "| left"
)


def render_status(snap: ProgressSnapshot, width: int = 100) -> str:
    """The status line, at most ``width`` characters (:data:`LEGEND` says what the parts are):
    counts first, then the configuration, the last latency against the bound, the accuracy against
    ground truth (named by ``snap.nds_label``), time left, the bandwidth and the note; the parts at
    the end of that order are dropped first when the line would not fit."""
    frames = f"{snap.frames} frame{'' if snap.frames == 1 else 's'}"
    counts = f"{frames} {snap.delivered} dlvd {snap.violations} viol {snap.lost} lost"
    parts: list[tuple[float, str]] = [(0, counts)]  # (priority: lower is kept longer, text)
    if snap.config is not None:
        parts.append((1, snap.config))
    if snap.frames and (snap.last_e2e_ms is not None or snap.lat_max_ms is not None):
        e2e = "-" if snap.last_e2e_ms is None else f"{snap.last_e2e_ms:.0f}"
        bound = f"/{snap.lat_max_ms:g}" if snap.lat_max_ms is not None else ""
        parts.append((2, f"e2e {e2e}{bound} ms"))
    if snap.nds_window is not None:  # kept longer than time left: the run's accuracy
        parts.append((2.5, f"{snap.nds_label} {snap.nds_window:.2f}"))
    if snap.bw_estimate_mbps is not None or snap.bw_true_mbps is not None:
        est, true = _mbps(snap.bw_estimate_mbps), _mbps(snap.bw_true_mbps)
        parts.append((4, f"bw {est}/{true} Mbit/s"))
    if (left := snap.time_left_s) is not None:
        parts.append((3, f"{math.ceil(left):.0f} s left"))
    if snap.note:
        parts.append((5, snap.note))
    keep = list(parts)
    while True:
        line = " | ".join(text for _, text in keep)
        if len(line) <= width or len(keep) == 1:
            return line
        keep.remove(max(keep, key=lambda p: p[0]))


class ProgressTracker:
    """Telemetry lines in, a snapshot out (a few counters: nothing grows per frame)."""

    def __init__(
        self, lat_max_ms: float | None, duration_s: float | None, nds_label: str = "accuracy"
    ) -> None:
        self.lat_max_ms = lat_max_ms
        self.duration_s = duration_s
        self.nds_label = nds_label  # what the telemetry's nds_window is measured on
        self.start: float | None = None  # the first capture, unless set by the caller
        self.frames = self.delivered = self.violations = self.lost = 0
        self._last: Mapping[str, Any] = {}
        self._last_e2e: float | None = None

    def add(self, rec: Mapping[str, Any]) -> None:
        self.frames += 1
        lost = bool(rec.get("lost"))
        self.lost += lost
        self.delivered += not lost
        self.violations += bool(rec.get("violation"))
        if self.start is None and isinstance(rec.get("capture_time"), (int, float)):
            self.start = float(rec["capture_time"])
        e2e = rec.get("e2e_ms")
        self._last_e2e = float(e2e) if isinstance(e2e, (int, float)) and not lost else None
        self._last = rec

    def snapshot(self, now: float, note: str | None = None) -> ProgressSnapshot:
        r = self._last

        def num(key: str) -> float | None:
            v = r.get(key)
            return float(v) if isinstance(v, (int, float)) else None

        return ProgressSnapshot(
            frames=self.frames, delivered=self.delivered, violations=self.violations,
            lost=self.lost, config=str(r["config"]) if r.get("config") is not None else None,
            bw_estimate_mbps=num("bw_estimate_mbps"), bw_true_mbps=num("bw_true_mbps"),
            last_e2e_ms=self._last_e2e, lat_max_ms=self.lat_max_ms,
            elapsed_s=0.0 if self.start is None else max(0.0, now - self.start),
            duration_s=self.duration_s, note=note, nds_window=num("nds_window"),
            nds_label=self.nds_label,
        )  # fmt: skip


def live_output(stream: TextIO, environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` gets a live (carriage-return) line: a terminal, and ``CI`` unset."""
    env = os.environ if environ is None else environ
    if env.get("CI"):
        return False
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed or not a file
        return False


class ProgressPrinter:
    """Shows snapshots on ``stream``: a rewritten line when ``live``, else a line every
    ``plain_interval_s``. ``now`` is the caller's clock (seconds)."""

    def __init__(
        self,
        stream: TextIO,
        live: bool,
        *,
        width: int | None = None,
        plain_interval_s: float = PLAIN_INTERVAL_S,
        live_interval_s: float = LIVE_INTERVAL_S,
        legend: str | None = LEGEND,
    ) -> None:
        self.stream = stream
        self.legend = legend
        self.live = live
        self.width = width
        self.plain_interval_s = plain_interval_s
        self.live_interval_s = live_interval_s
        self._last_at: float | None = None
        self._shown = 0  # characters of the live line now on screen
        self._line = ""  # the live line now on screen

    def _width(self) -> int:
        if self.width is not None:
            return self.width
        if self.live:
            return max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        return 100

    def show(self, snap: ProgressSnapshot, now: float, force: bool = False) -> bool:
        """Print ``snap`` if its interval has passed (or ``force``); whether it printed."""
        interval = self.live_interval_s if self.live else self.plain_interval_s
        if not force and self._last_at is not None and now - self._last_at < interval:
            return False
        if self._last_at is None and self.legend:
            self.stream.write(self.legend + "\n")
        self._last_at = now
        line = render_status(snap, self._width())
        if self.live:
            if line == self._line:
                return False  # the terminal shows it already
            self._line = line
            pad = " " * max(0, self._shown - len(line))
            self.stream.write("\r" + line + pad)
            self._shown = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        return True

    def close(self) -> None:
        """End the live line (the last status stays on screen)."""
        if self.live and self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown, self._line = 0, ""


class TelemetryTail:
    """The complete lines appended to a telemetry file since the last call, as dicts.

    A file that does not exist yet gives nothing; one that shrank (rewritten) is read from its
    start again; a line that is not a JSON object is skipped; at most ``MAX_TAIL_BYTES`` are read
    per call."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._offset = 0
        self._partial = b""
        self.skipped = 0

    def read_new(self) -> list[dict[str, Any]]:
        try:
            size = self.path.stat().st_size
            if size < self._offset:
                self._offset, self._partial = 0, b""
            with self.path.open("rb") as f:
                f.seek(self._offset)
                data = f.read(MAX_TAIL_BYTES)
        except OSError:
            return []
        self._offset += len(data)
        buf = self._partial + data
        *lines, rest = buf.split(b"\n")
        self._partial = rest if len(rest) < MAX_TAIL_BYTES else b""
        out = []
        for line in lines:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                self.skipped += 1
                continue
            if isinstance(rec, dict):
                out.append(rec)
            else:
                self.skipped += 1
        return out
