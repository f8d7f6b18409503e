"""A run's summary as about a dozen lines for a person (the full JSON stays in ``summary.json``).

:func:`summary_lines` is a pure function of a vehicle summary (:func:`vehicle.summary.summarize`,
live or simulated) or a fleet summary (``bevsplit simulate --vehicles N``): frames, delivered,
violations, lost, latency p50/p95/max, selection shares, estimator error, both accuracies (the
paper's mean and the accuracy in time, with the rule), and where the files are. Every line fits
``width`` columns (long lists wrap onto indented lines; nothing is cut), save a single word
longer than the width (a long path), which is kept whole.
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from common.datasets.metric_names import GROUND_TRUTH_NDS

#: The width of the label column.
LABEL = 11
#: Selection shares shown by name before the rest are summed as "others".
TOP_CONFIGS = 5
#: A number and its unit (or a configuration and its share) stay on one line.
_KEEP = re.compile(r"(?<=\d) (?=%|ms\b|Mbit/s)")
_NBSP = "\u00a0"  # textwrap breaks only at ASCII whitespace


def _ms(v: Any) -> str:
    return "-" if v is None else f"{float(v):.1f} ms"


def _pct(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f} %" if whole else "-"


def _acc(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3f}"


def selection_text(selection: Mapping[str, float], top: int = TOP_CONFIGS, space: str = " ") -> str:
    """``split=1,fp16 65 %, split=1,fp32 34 %, ...``, largest first, the tail as ``others``;
    ``space`` joins each configuration to its share."""
    ranked = sorted(selection.items(), key=lambda kv: (-kv[1], kv[0]))
    parts = [f"{k}{space}{v * 100:.0f} %" for k, v in ranked[:top]]
    rest = sum(v for _, v in ranked[top:])
    if len(ranked) > top:
        parts.append(f"{len(ranked) - top}{space}others{space}{rest * 100:.0f} %")
    return ", ".join(parts) if parts else "-"


def _fields(s: Mapping[str, Any]) -> Iterable[tuple[str, str]]:
    frames = int(s.get("frames") or 0)
    delivered, lost = int(s.get("delivered") or 0), int(s.get("lost") or 0)
    extra = f", fallback {s['fallback_frames']}" if s.get("fallback_frames") else ""
    who = f" from {s['vehicles']} vehicles" if s.get("vehicles", 1) != 1 else ""
    yield "frames", f"{frames}{who}: delivered {delivered}, lost {lost}{extra}"
    viol = int(s.get("violations") or 0)
    bound = f"lat_max {s['lat_max_ms']:g} ms" if s.get("lat_max_ms") is not None else "the bound"
    yield "violations", f"{viol} ({_pct(viol, frames)}) missed {bound}"
    lat = s.get("latency_ms")
    if lat:
        yield (
            "latency",
            f"p50 {_ms(lat.get('p50'))}, p95 {_ms(lat.get('p95'))}, max {_ms(lat.get('max'))} "
            "(end to end, delivered frames)",
        )
    if s.get("selection"):
        yield "selection", selection_text(s["selection"], space=_NBSP)
    err = s.get("estimator_error")
    if err and err.get("samples"):
        name = (s.get("settings") or {}).get("estimator")
        rel = f" ({err['mean_rel'] * 100:.1f} %)" if err.get("mean_rel") is not None else ""
        yield (
            "estimator",
            f"{name + ': ' if name else ''}mean |error| {err['mean_abs_mbps']:.2f} Mbit/s{rel}, "
            f"RMSE {err['rmse_mbps']:.2f} Mbit/s over {err['samples']} frames",
        )
    acc = s.get("accuracy")
    if acc and acc.get("mean") is not None:
        metric = acc.get("label") or acc.get("metric") or "accuracy"
        unscored = acc.get("unscored_frames") or 0
        left_out = f"; {unscored} frames not in the profile left out" if unscored else ""
        yield (
            "accuracy",
            (
                f"profile's {metric}: mean {_acc(acc['mean'])} (every frame its configuration's, "
                f"the paper's measure); in time {_acc(acc.get('in_time'))}{left_out}"
            ),
        )
        rule = (acc.get("in_time_rule") or {}).get("description")
        if rule:
            yield "", f"in time: {rule}"
    truth = s.get("accuracy_vs_ground_truth")
    if truth and truth.get("frames"):
        what = truth.get("metric") or GROUND_TRUTH_NDS
        delivered = (truth.get("delivered") or {}).get("nds")
        in_time = (truth.get("in_time") or {}).get("nds")
        yield (
            "measured",
            f"{what}: {_acc(delivered)} over the {truth.get('delivered_frames', 0)} delivered "
            f"frames, in time {_acc(in_time)} over all {truth['frames']} (accuracy.jsonl)",
        )
    if s.get("engine"):
        yield "engine", f"{s['engine']}, profile {s.get('profile', '-')}"


def summary_lines(
    summary: Mapping[str, Any],
    run_dir: Path | str | None = None,
    files: Iterable[str] = ("summary.json", "telemetry.jsonl", "report.json", "timeline.png"),
    extra: Iterable[tuple[str, str]] = (),
    width: int = 100,
) -> list[str]:
    """The summary's lines, each at most ``width`` columns; ``extra`` adds (label, text) rows
    before the files (e.g. the link shaper's accuracy)."""
    rows = list(_fields(summary)) + list(extra)
    if run_dir is not None:
        rows.append(("files", f"{run_dir}/: {', '.join(files)} (summary.json: the full JSON)"))
    out: list[str] = []
    body = max(20, width - LABEL - 1)
    for label, text in rows:
        glued = _KEEP.sub(_NBSP, text)
        wrapped = textwrap.wrap(glued, body, break_long_words=False, break_on_hyphens=False)
        for i, chunk in enumerate(wrapped or [""]):
            line = f"{(label if i == 0 else ''):<{LABEL}} {chunk}".rstrip()
            out.append(line.replace(_NBSP, " "))
    return out
