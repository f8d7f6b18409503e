"""A live run as a latency-breakdown table (like the paper's Table 4) and plots over time.

Input: a vehicle run folder (``telemetry.jsonl``, one line per frame, and ``summary.json``), or a
folder of them (:func:`run_folders`: a simulation's ``vehicle-<id>/``). For
every configuration used it gives the measured mean and spread of each stage (``backbone``;
``compress`` = clip + quantize + compress on the vehicle; ``upload`` = the fragment train's duration
at the cloud; ``network`` = the rest of the round trip: one-way delays, queueing and the reply's
transfer; ``decompress``, ``head`` and ``cpm`` in the cloud; ``inference`` for onboard frames), the
end-to-end latency, the latency the profile predicted for those frames, the mean prediction error,
and the counts (frames, violations, lost). The terminal tables are
:mod:`common.reports.breakdown_table`'s (two tables that fit 100 columns); the plots over time and
the report a run folder gets are :mod:`common.reports.run_timeline`'s.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.adaptation.keys import ConfigKey
from common.datasets.metric_names import GROUND_TRUTH_NDS
from common.inputs import InputFileError, parse_json, read_text
from common.quote import quote

STAGES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("backbone", ("backbone_ms",)),
    ("compress", ("clip_ms", "quantize_ms", "compression_ms")),
    ("inference", ("inference_ms",)),
    ("upload", ("upload_ms",)),
    ("network", ("network_ms",)),
    ("decompress", ("decompression_ms",)),
    ("head", ("head_ms",)),
    ("cpm", ("cpm_ms",)),
)


class RunReportError(ValueError):
    """A run folder is missing or malformed (names the file and line)."""


def run_folders(path: Path) -> list[Path]:
    """The vehicle run folders at ``path``: itself when it holds ``telemetry.jsonl``, else its
    subfolders that do (a simulation of several vehicles writes one per vehicle, ``vehicle-<id>/``),
    in the order of the numbers in their names."""
    path = Path(path)
    if (path / "telemetry.jsonl").is_file():
        return [path]
    if not path.is_dir():
        raise RunReportError(f"{path}: no such run folder")
    found = [d for d in path.iterdir() if (d / "telemetry.jsonl").is_file()]
    if not found:
        raise RunReportError(
            f"{path}: no telemetry in this run folder, nor in a vehicle folder under it"
        )
    return sorted(found, key=_natural_key)


def _natural_key(folder: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", folder.name)]


#: Telemetry fields and their types, as the vehicle writes them (any other field is kept as is;
#: ``*_ms`` and ``*_mbps`` fields are numbers too). None is allowed for each but ``config``.
_BOOL_FIELDS = frozenset({"lost", "violation", "late", "cpm_decoded"})
#: The config of a cycle the cell allocator did not admit (vehicle.controller.HELD).
HELD = "held"
_NUMBER_FIELDS = frozenset({"capture_time", "bytes", "fragments", "objects", "cpm_objects", "seq"})
_TEXT_FIELDS = frozenset({"mode", "status", "engine"})
#: Telemetry files larger than this are not read (a day of frames at 100 Hz is about 4 GB less).
MAX_TELEMETRY_BYTES = 2 << 30


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def check_record(rec: Any, where: str) -> dict[str, Any]:
    """One telemetry line's record, its fields of the types the readers rely on;
    :class:`RunReportError` naming ``where`` and the field otherwise."""
    if not isinstance(rec, dict):
        raise RunReportError(
            f"{where}: a telemetry line is a JSON object, got {type(rec).__name__}"
        )
    config = rec.get("config")
    if not isinstance(config, str):
        raise RunReportError(f"{where}: a telemetry line needs a 'config' (a string)")
    try:
        if config != HELD:  # a cycle the cell allocator did not admit (nothing sent)
            ConfigKey.parse(config)
    except ValueError as exc:
        raise RunReportError(f"{where}: config: {exc}") from None
    for k, v in rec.items():
        if v is None:
            continue
        if k in _BOOL_FIELDS:
            ok, want = isinstance(v, bool), "true or false"
        elif k in _NUMBER_FIELDS or k.endswith(("_ms", "_mbps")):
            ok, want = _is_number(v), "a finite number"
        elif k in _TEXT_FIELDS:
            ok, want = isinstance(v, str), "a string"
        else:
            continue
        if not ok:
            raise RunReportError(f"{where}: {quote(k)}: expected {want}, got {quote(v)}")
    return rec


def load_telemetry(run_dir: Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / "telemetry.jsonl"
    if not path.is_file():
        raise RunReportError(f"{path}: no telemetry in this run folder")
    try:
        text = read_text(path, MAX_TELEMETRY_BYTES)
    except InputFileError as exc:
        raise RunReportError(str(exc)) from None
    records = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{lineno}"
        try:
            rec = parse_json(line, where)
        except InputFileError as exc:
            raise RunReportError(str(exc)) from None
        records.append(check_record(rec, where))
    if not records:
        raise RunReportError(f"{path}: the run has no frames")
    return records


def load_summary(run_dir: Path) -> dict[str, Any]:
    """A run's ``summary.json`` (``{}`` when there is none), the fields the report reads
    checked; :class:`RunReportError` naming the file and the field otherwise."""
    path = Path(run_dir) / "summary.json"
    if not path.exists():
        return {}
    try:
        summary = parse_json(read_text(path), str(path))
    except InputFileError as exc:
        raise RunReportError(str(exc)) from None
    if not isinstance(summary, dict):
        raise RunReportError(f"{path}: a summary is a JSON object, got {type(summary).__name__}")
    lat = summary.get("lat_max_ms")
    if lat is not None and not (_is_number(lat) and lat > 0):
        raise RunReportError(f"{path}: lat_max_ms: expected a positive number, got {quote(lat)}")
    acc = summary.get("accuracy")
    if acc is not None:
        if not isinstance(acc, dict):
            raise RunReportError(f"{path}: accuracy: expected an object, got {quote(acc)}")
        for k in ("mean", "in_time"):
            if acc.get(k) is not None and not _is_number(acc[k]):
                raise RunReportError(
                    f"{path}: accuracy.{k}: expected a number, got {quote(acc[k])}"
                )
        rule = acc.get("in_time_rule")
        if rule is not None and not (
            isinstance(rule, dict) and isinstance(rule.get("description", ""), str)
        ):
            raise RunReportError(f"{path}: accuracy.in_time_rule: expected an object")
        if acc.get("metric") is not None and not isinstance(acc["metric"], str):
            raise RunReportError(f"{path}: accuracy.metric: expected a string")
    return summary


def _stage_value(rec: dict[str, Any], keys: Sequence[str]) -> float | None:
    vals = [rec.get(k) for k in keys]
    if all(v is None for v in vals):
        return None
    return float(sum(v for v in vals if v is not None))


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return float(np.mean(values)), float(np.std(values)) if len(values) > 1 else None


def breakdown(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per configuration, in order of first use."""
    order: list[str] = []
    for r in records:
        if r["config"] not in order:
            order.append(r["config"])
    rows = []
    for key in order:
        sel = [r for r in records if r["config"] == key]
        done = [r for r in sel if not r.get("lost") and r.get("e2e_ms") is not None]
        row: dict[str, Any] = {
            "config": key,
            "frames": len(sel),
            "delivered": len(done),
            "lost": sum(1 for r in sel if r.get("lost")),
            "violations": sum(1 for r in sel if r.get("violation")),
        }
        for name, keys in STAGES:
            mean, std = _mean_std([v for r in done if (v := _stage_value(r, keys)) is not None])
            row[f"{name}_ms"] = mean
            row[f"{name}_std_ms"] = std
        row["e2e_ms"], row["e2e_std_ms"] = _mean_std([float(r["e2e_ms"]) for r in done])
        pairs = [
            (float(r["e2e_ms"]), float(r["predicted_ms"]))
            for r in done
            if r.get("predicted_ms") is not None
        ]
        row["predicted_ms"] = float(np.mean([p for _, p in pairs])) if pairs else None
        row["mean_abs_prediction_error_ms"] = (
            float(np.mean([abs(a - p) for a, p in pairs])) if pairs else None
        )
        row["mean_prediction_error_ms"] = (
            float(np.mean([a - p for a, p in pairs])) if pairs else None
        )
        row["kbytes"] = float(np.mean([r.get("bytes", 0) for r in done])) / 1e3 if done else None
        rows.append(row)
    return rows


def accuracy_text(summary: dict[str, Any]) -> str | None:
    """``profile accuracy (NDS on the bevsplit world (seed 5000)): mean 0.296, in time 0.279
    (late or lost frames score 0 ...)`` from a summary's ``accuracy`` block (``None`` without
    one): each frame scores its configuration's accuracy in the profile, named as the profile
    names it (``label``; the paper's profile: ``NDS``). With the accuracy measured against ground
    truth (``accuracy_vs_ground_truth``), that follows, named by its frames."""
    acc = summary.get("accuracy") or {}
    if acc.get("mean") is None:
        return None
    rule = (acc.get("in_time_rule") or {}).get("description", "")
    in_time = "-" if acc.get("in_time") is None else f"{acc['in_time']:.3f}"
    text = (
        f"profile accuracy ({acc.get('label') or acc.get('metric')}): mean {acc['mean']:.3f} "
        f"(the paper's measure), in time {in_time}" + (f" ({rule})" if rule else "")
    )
    truth = summary.get("accuracy_vs_ground_truth") or {}
    if truth.get("frames"):
        delivered = (truth.get("delivered") or {}).get("nds")
        measured = (truth.get("in_time") or {}).get("nds")
        text += (
            f"; measured: {truth.get('metric') or GROUND_TRUTH_NDS} {_num(delivered)} over the "
            f"delivered frames, in time {_num(measured)}"
        )
    return text


def _num(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3f}"


#: Width of the windows of the adaptation's figures over time (selection shares, violation rate).
WINDOW_S = 10.0


def windows(records: list[dict[str, Any]], window_s: float = WINDOW_S) -> list[dict[str, Any]]:
    """The adaptation over time, like the paper's Figures 9-10 over budgets: per window of
    ``window_s`` seconds from the first capture, its frames, the share of them violated or lost,
    and each configuration's share."""
    if not window_s > 0:
        raise ValueError(f"window must be positive, got {window_s}")
    t0 = min(float(r["capture_time"]) for r in records)
    out: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(int((float(r["capture_time"]) - t0) // window_s), []).append(r)
    rows = []
    for i in sorted(out):
        sel = out[i]
        n = len(sel)
        shares: dict[str, float] = {}
        for r in sel:
            shares[str(r["config"])] = shares.get(str(r["config"]), 0.0) + 1.0 / n
        rows.append(
            {
                "start_s": i * window_s,
                "frames": n,
                "violation_rate": sum(1 for r in sel if r.get("violation") or r.get("lost")) / n,
                "selection": dict(sorted(shares.items())),
            }
        )
    return rows
