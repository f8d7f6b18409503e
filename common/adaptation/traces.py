"""Bandwidth traces: reading three formats, synthesising seeded ones, statistics.

A :class:`Trace` is a piecewise-constant rate series: sample ``i`` holds over
``[times_s[i], times_s[i + 1])`` and the last one for ``interval_s``. Bandwidth is in Mbit/s and
never negative; a zero is a valid sample (a dead link).

Formats (detected from content, or named):

- ``csv``: ``time_s,bandwidth_mbps`` (header optional), any regular interval;
- ``mahimahi``: one integer millisecond timestamp per line, each a delivery opportunity for one
  1500-byte packet; converted to a rate series at ``interval_s``;
- ``gnettrack``: the G-NetTrack Pro CSV export (as in the 5G driving dataset of Raca et al.), a
  chosen rate column in kbit/s (``DL_bitrate`` by default); rows are taken ``interval_s`` apart,
  since the export's ``Timestamp`` has one-second resolution and repeats.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.inputs import InputFileError, read_text

FORMATS = ("csv", "mahimahi", "gnettrack")
#: A trace file larger than this is not read (a day of 1-ms samples is about 40 MB).
MAX_TRACE_BYTES = 512 << 20
MAHIMAHI_PACKET_BITS = 1500 * 8
GNETTRACK_DEFAULT_COLUMN = "DL_bitrate"
#: Relative spread of the sample spacing tolerated in a ``csv`` trace.
CSV_INTERVAL_TOLERANCE = 0.05


class TraceError(ValueError):
    """A trace could not be read; the message names the file, line and what was wrong."""


@dataclass(frozen=True)
class Trace:
    """A piecewise-constant bandwidth series (Mbit/s)."""

    times_s: np.ndarray
    mbps: np.ndarray
    interval_s: float
    name: str = "trace"
    meta: dict[str, object] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64)
        rates = np.asarray(self.mbps, dtype=np.float64)
        if times.ndim != 1 or times.shape != rates.shape:
            raise TraceError(f"{self.name}: times and rates must be 1-D of equal length")
        if len(times) == 0:
            raise TraceError(f"{self.name}: the trace is empty")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(rates))):
            raise TraceError(f"{self.name}: times and rates must be finite")
        if np.any(rates < 0):
            raise TraceError(f"{self.name}: bandwidth must not be negative")
        if np.any(np.diff(times) <= 0):
            raise TraceError(f"{self.name}: times must be strictly increasing")
        if not self.interval_s > 0:
            raise TraceError(f"{self.name}: interval must be positive, got {self.interval_s}")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "mbps", rates)

    def __len__(self) -> int:
        return len(self.mbps)

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0] + self.interval_s)

    def rate_at(self, t: float | np.ndarray, *, loop: bool = False) -> float | np.ndarray:
        """Bandwidth at time ``t`` (seconds from the trace start).

        Before the start the first sample holds; past the end the last one holds, or with
        ``loop=True`` the trace repeats.
        """
        tt = np.asarray(t, dtype=np.float64) + self.times_s[0]
        if loop:
            tt = self.times_s[0] + np.mod(tt - self.times_s[0], self.duration_s)
        idx = np.clip(np.searchsorted(self.times_s, tt, side="right") - 1, 0, len(self) - 1)
        out = self.mbps[idx]
        return float(out) if np.ndim(out) == 0 else out

    def scaled(self, factor: float) -> Trace:
        """The same trace with every rate multiplied by ``factor`` (a bandwidth budget)."""
        if factor < 0 or not math.isfinite(factor):
            raise TraceError(f"scale factor must be finite and >= 0, got {factor}")
        return Trace(self.times_s, self.mbps * factor, self.interval_s, self.name, dict(self.meta))

    def stats(self) -> dict[str, float]:
        """Duration, sample count, mean, standard deviation, extremes and percentiles (Mbit/s)."""
        r = self.mbps
        pct = np.percentile(r, [5, 25, 50, 75, 95])
        return {
            "duration_s": self.duration_s,
            "samples": len(self),
            "interval_s": self.interval_s,
            "mean_mbps": float(r.mean()),
            "std_mbps": float(r.std()),
            "min_mbps": float(r.min()),
            "p5_mbps": float(pct[0]),
            "p25_mbps": float(pct[1]),
            "p50_mbps": float(pct[2]),
            "p75_mbps": float(pct[3]),
            "p95_mbps": float(pct[4]),
            "max_mbps": float(r.max()),
            "zero_share": float(np.mean(r == 0)),
        }


# ---------------------------------------------------------------------------------------- reading


def detect_format(text: str, source: str = "<text>") -> str:
    """Name the format of a trace from its first non-empty line."""
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if "DL_bitrate" in s or "UL_bitrate" in s or s.startswith("Timestamp,"):
            return "gnettrack"
        if "," in s:
            return "csv"
        if s.isdigit():
            return "mahimahi"
        raise TraceError(f"{source}: cannot tell the trace format from its first line: {s[:60]!r}")
    raise TraceError(f"{source}: the trace is empty")


def load_trace(
    path: str | Path,
    format: str | None = None,
    column: str | None = None,
    interval_s: float = 1.0,
) -> Trace:
    """Read a trace file in any of :data:`FORMATS` (detected from content unless ``format``)."""
    p = Path(path)
    if not p.exists():
        raise TraceError(f"{p}: no such trace file")
    try:
        text = read_text(p, MAX_TRACE_BYTES)  # a regular file: a FIFO or device is refused
    except InputFileError as exc:
        raise TraceError(str(exc)) from None
    return parse_trace(text, format=format, column=column, interval_s=interval_s, source=str(p))


def parse_trace(
    text: str,
    format: str | None = None,
    column: str | None = None,
    interval_s: float = 1.0,
    source: str = "<text>",
) -> Trace:
    fmt = format or detect_format(text, source)
    if fmt not in FORMATS:
        raise TraceError(f"{source}: unknown trace format {fmt!r}; expected one of {FORMATS}")
    if not interval_s > 0:
        raise TraceError(f"{source}: interval must be positive, got {interval_s}")
    name = Path(source).name
    if fmt == "csv":
        if column is not None:
            raise TraceError(f"{source}: --column applies to gnettrack traces only")
        return _parse_csv(text, source, name)
    if fmt == "mahimahi":
        return _parse_mahimahi(text, source, name, interval_s)
    return _parse_gnettrack(text, source, name, column or GNETTRACK_DEFAULT_COLUMN, interval_s)


def _number(value: str, source: str, lineno: int, what: str) -> float:
    v = value.strip()
    if not v:
        raise TraceError(f"{source}:{lineno}: empty {what}")
    try:
        x = float(v)
    except ValueError:
        raise TraceError(f"{source}:{lineno}: {what} is not a number: {v!r}") from None
    if not math.isfinite(x):
        raise TraceError(f"{source}:{lineno}: {what} is not finite: {v!r}")
    return x


def _parse_csv(text: str, source: str, name: str) -> Trace:
    times: list[float] = []
    rates: list[float] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if not times and cells[0].lower().startswith("time"):
            continue  # header
        if len(cells) != 2:
            raise TraceError(
                f"{source}:{lineno}: expected 2 columns (time_s,bandwidth_mbps), got {len(cells)}"
            )
        t = _number(cells[0], source, lineno, "time")
        r = _number(cells[1], source, lineno, "bandwidth")
        if r < 0:
            raise TraceError(f"{source}:{lineno}: bandwidth is negative: {r}")
        if times and t <= times[-1]:
            raise TraceError(
                f"{source}:{lineno}: time {t} does not increase (previous {times[-1]})"
            )
        times.append(t)
        rates.append(r)
    if not times:
        raise TraceError(f"{source}: the trace has no samples")
    t_arr = np.asarray(times) - times[0]
    if len(times) == 1:
        interval = 1.0
    else:
        d = np.diff(t_arr)
        interval = float(np.median(d))
        bad = np.flatnonzero(np.abs(d - interval) > CSV_INTERVAL_TOLERANCE * interval)
        if bad.size:
            i = int(bad[0])
            raise TraceError(
                f"{source}: samples are not regularly spaced: gap of {d[i]:g} s after time "
                f"{times[i]:g} (the median interval is {interval:g} s)"
            )
    return Trace(t_arr, np.asarray(rates), interval, name, {"format": "csv", "source": source})


def _parse_mahimahi(text: str, source: str, name: str, interval_s: float) -> Trace:
    stamps: list[int] = []
    for lineno, line in enumerate(text.rstrip().splitlines(), start=1):
        s = line.strip()
        if not s:
            raise TraceError(f"{source}:{lineno}: empty line in a mahimahi trace")
        try:
            ms = int(s)
        except ValueError:
            raise TraceError(
                f"{source}:{lineno}: not an integer millisecond timestamp: {s!r}"
            ) from None
        if ms < 0:
            raise TraceError(f"{source}:{lineno}: negative timestamp {ms}")
        if stamps and ms < stamps[-1]:
            raise TraceError(f"{source}:{lineno}: timestamp {ms} goes back (previous {stamps[-1]})")
        stamps.append(ms)
    if not stamps:
        raise TraceError(f"{source}: the trace has no samples")
    # A mahimahi trace repeats with period equal to its last timestamp.
    period_ms = max(stamps[-1], 1)
    bin_ms = interval_s * 1000.0
    n_bins = max(1, math.ceil(period_ms / bin_ms))
    idx = np.minimum((np.asarray(stamps, dtype=np.float64) // bin_ms).astype(np.int64), n_bins - 1)
    counts = np.bincount(idx, minlength=n_bins).astype(np.float64)
    widths = np.full(n_bins, bin_ms)
    widths[-1] = period_ms - bin_ms * (n_bins - 1)
    mbps = counts * MAHIMAHI_PACKET_BITS / (widths * 1000.0)
    times = np.arange(n_bins) * interval_s
    meta = {"format": "mahimahi", "source": source, "period_ms": period_ms}
    return Trace(times, mbps, interval_s, name, meta)


def _parse_gnettrack(text: str, source: str, name: str, column: str, interval_s: float) -> Trace:
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    rates: list[float] = []
    col = -1
    for lineno, row in enumerate(reader, start=1):
        if not row or all(not c.strip() for c in row):
            continue
        if header is None:
            header = [c.strip() for c in row]
            if column not in header:
                rate_cols = [h for h in header if h.endswith("bitrate")]
                raise TraceError(
                    f"{source}:{lineno}: no column {column!r} in the header (rate columns: "
                    f"{', '.join(rate_cols) or 'none'})"
                )
            col = header.index(column)
            continue
        if len(row) <= col:
            raise TraceError(f"{source}:{lineno}: the row has no {column!r} field")
        kbps = _number(row[col], source, lineno, column)
        if kbps < 0:
            raise TraceError(f"{source}:{lineno}: {column} is negative: {kbps}")
        rates.append(kbps / 1000.0)
    if header is None or not rates:
        raise TraceError(f"{source}: the trace has no samples")
    times = np.arange(len(rates)) * interval_s
    meta = {"format": "gnettrack", "source": source, "column": column}
    return Trace(times, np.asarray(rates), interval_s, name, meta)


# ---------------------------------------------------------------------------------------- writing


def rotated(trace: Trace, offset_s: float) -> Trace:
    """The looping trace as seen from ``offset_s`` seconds into it: what a link that started
    ``trace`` ``offset_s`` seconds ago replays from now on (its time 0 is ``offset_s``, modulo the
    trace's duration; the sample the offset falls in is split in two)."""
    if not math.isfinite(offset_s):
        raise TraceError(f"offset must be finite, got {offset_s}")
    rel = trace.times_s - trace.times_s[0]
    ends = np.append(rel[1:], trace.duration_s)
    off = float(np.mod(offset_s, trace.duration_s))
    i = int(np.searchsorted(rel, off, side="right") - 1)
    if off == rel[i]:
        starts = np.concatenate([rel[i:], rel[:i] + trace.duration_s]) - off
        rates = np.concatenate([trace.mbps[i:], trace.mbps[:i]])
        last = ends[i - 1] - rel[i - 1] if i > 0 else trace.interval_s
    else:  # [off, end_i), samples after i, the wrapped ones, then [start_i, off)
        starts = np.concatenate([[off], rel[i + 1 :], rel[: i + 1] + trace.duration_s]) - off
        rates = np.concatenate([trace.mbps[i:], trace.mbps[: i + 1]])
        last = off - rel[i]
    meta = {**trace.meta, "rotated_by_s": off}
    return Trace(starts, rates, float(last), f"{trace.name}@{off:g}s", meta)


def to_csv(trace: Trace) -> str:
    lines = ["time_s,bandwidth_mbps"]
    lines += [f"{t:.6g},{r:.6g}" for t, r in zip(trace.times_s, trace.mbps, strict=True)]
    return "\n".join(lines) + "\n"


def write_csv(trace: Trace, path: str | Path) -> None:
    Path(path).write_text(to_csv(trace))


# ------------------------------------------------------------------------------------- synthesis

#: The Porto uplink trace of the paper: 654 s at 1 Hz, mean 25.8 Mbit/s, std 12.1 Mbit/s.
PAPER_PORTO = {"mean_mbps": 25.8, "std_mbps": 12.1, "duration_s": 654.0, "interval_s": 1.0}
#: Lag-1 autocorrelation (in log space) of the default synthetic trace. The paper does not report
#: one; 0.8 at 1 Hz gives fades lasting several seconds, as in the real 5G traces.
DEFAULT_AUTOCORR = 0.8


def synth_trace(
    mean_mbps: float = PAPER_PORTO["mean_mbps"],
    std_mbps: float = PAPER_PORTO["std_mbps"],
    duration_s: float = PAPER_PORTO["duration_s"],
    interval_s: float = PAPER_PORTO["interval_s"],
    autocorr: float = DEFAULT_AUTOCORR,
    seed: int = 0,
    exact_moments: bool = True,
) -> Trace:
    """A seeded log-normal AR(1) bandwidth series.

    The log-rate follows an AR(1) process with lag-1 correlation ``autocorr``; the marginal is
    log-normal with the requested mean and standard deviation, so bandwidth is never negative. With
    ``exact_moments`` the realised series is mapped by ``a * x**b`` (monotone, positive) so that its
    sample mean and standard deviation equal the requested ones exactly.
    """
    for label, v in (("mean", mean_mbps), ("duration", duration_s), ("interval", interval_s)):
        if not (math.isfinite(v) and v > 0):
            raise TraceError(f"synthetic trace: {label} must be positive, got {v}")
    if not (math.isfinite(std_mbps) and std_mbps >= 0):
        raise TraceError(f"synthetic trace: std must be >= 0, got {std_mbps}")
    if not -1.0 < autocorr < 1.0:
        raise TraceError(f"synthetic trace: autocorrelation must be in (-1, 1), got {autocorr}")
    n = max(1, round(duration_s / interval_s))
    times = np.arange(n) * interval_s
    if std_mbps == 0 or n == 1:
        return Trace(times, np.full(n, mean_mbps), interval_s, "synthetic", _synth_meta(locals()))
    sigma2 = math.log1p((std_mbps / mean_mbps) ** 2)
    mu = math.log(mean_mbps) - sigma2 / 2
    rng = np.random.default_rng(seed)
    eps = rng.standard_normal(n)
    z = np.empty(n)
    z[0] = eps[0]
    innov = math.sqrt(1 - autocorr**2)
    for i in range(1, n):
        z[i] = autocorr * z[i - 1] + innov * eps[i]
    x = np.exp(mu + math.sqrt(sigma2) * z)
    if exact_moments:
        x = _match_moments(x, mean_mbps, std_mbps)
    return Trace(times, x, interval_s, "synthetic", _synth_meta(locals()))


def _synth_meta(args: dict[str, object]) -> dict[str, object]:
    keys = ("mean_mbps", "std_mbps", "duration_s", "interval_s", "autocorr", "seed")
    return {"format": "synthetic", **{k: args[k] for k in keys}}


def _match_moments(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    """Map ``x`` (positive) by ``a * x**b`` so the sample mean/std are ``mean``/``std``."""
    target_cv = std / mean
    lx = np.log(x)
    lx = lx - lx.mean()

    def cv(b: float) -> float:
        y = np.exp(b * lx)
        return float(y.std() / y.mean())

    lo, hi = 0.0, 1.0
    while cv(hi) < target_cv and hi < 1e3:
        hi *= 2
    for _ in range(100):
        mid = (lo + hi) / 2
        if cv(mid) < target_cv:
            lo = mid
        else:
            hi = mid
    y = np.exp((lo + hi) / 2 * lx)
    return y * (mean / y.mean())
