"""A vehicle run's records (pure): a frame's telemetry line, the node's counters, and the exit
summary from the telemetry lines."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from common.adaptation.in_time import ZERO_RULE, mean_in_time
from common.adaptation.keys import ConfigKey
from common.adaptation.profile import Profile
from common.perception.cpm import decode_cpm
from vehicle.controller import ConfigEstimate, FrameResult
from vehicle.protocol import VehicleProtocol

_CONTROLLER_COUNTERS = (
    "cycles", "frames", "replies", "pongs", "probes", "late_replies", "expired_replies",
    "unknown_replies", "fallbacks", "recoveries", "bw_samples", "bw_refused", "backoffs",
)  # fmt: skip


def count_cpm_objects(segments: Iterable[bytes]) -> tuple[int | None, bool]:
    """Objects in the CPM segments, and whether they all decoded (else ``None, False``)."""
    total = 0
    try:
        for seg in segments:
            total += len(decode_cpm(seg).objects)
    except ValueError:
        return None, False
    return total, True


def telemetry_line(
    r: FrameResult,
    *,
    vehicle_id: int,
    lat_max_ms: float,
    bw_true_mbps: float | None,
    decode_cpm: bool,
    engine: str = "torch",
) -> dict[str, Any]:
    """One frame's telemetry line: its result, and what the node knows around it (the compute
    engine that made it included)."""
    rec = r.telemetry()
    rec["engine"] = engine
    rec["vehicle"] = vehicle_id
    rec["mode"] = "fallback" if r.fallback else "hybrid"
    rec["lat_max_ms"] = lat_max_ms
    rec["bw_true_mbps"] = bw_true_mbps
    rec["cpm_objects"] = None
    rec["cpm_decoded"] = None
    if decode_cpm and r.cpm:
        rec["cpm_objects"], rec["cpm_decoded"] = count_cpm_objects(r.cpm)
    return rec


def protocol_status(p: VehicleProtocol, now: float) -> dict[str, Any]:
    """The protocol's and the controller's counters (the driver adds its own)."""
    ctl = p.controller
    return {
        "fallback": ctl.fallback,
        **{k: getattr(ctl.stats, k) for k in _CONTROLLER_COUNTERS},
        "bw_estimate_mbps": ctl.estimator.estimate(now),
        "overruns": p.stats.overruns,
        "bad_replies": dict(p.stats.bad_replies),
        "reply_reassembly": {
            "lost": dict(p.reassembler.stats.frames_lost),
            "drops": dict(p.reassembler.stats.drops),
        },
    }


def estimates_summary(estimates: Mapping[ConfigKey, ConfigEstimate]) -> dict[str, dict[str, Any]]:
    """The latency model's terms of each configuration at the end of the run."""
    return {
        str(k): {
            "local_ms": c.local_ms,
            "cloud_ms": c.cloud_ms,
            "downlink_ms": c.downlink_ms,
            "payload_bits": c.payload_bits,
            "samples": c.samples,
        }
        for k, c in estimates.items()
    }


def config_accuracies(profile: Profile) -> dict[str, float]:
    """The profile's accuracy of every configuration by its key's string (enabled or not)."""
    return {str(c.key): float(c.accuracy) for c in profile.configs}


def _frame_accuracy(rec: Mapping[str, Any], table: Mapping[str, float]) -> float | None:
    """A frame's configuration's accuracy; an onboard fallback frame (config ``onboard``) takes
    its precision's onboard row, else the profile's first onboard row; a held frame (not
    admitted by the cell allocator, nothing sent) 0; ``None``: not in the profile."""
    key = str(rec.get("config"))
    if key == "held":  # a cycle the cell allocator did not admit: no result at all
        return 0.0
    if key in table:
        return table[key]
    if key.startswith("onboard"):
        if (q := rec.get("precision")) is not None and f"onboard,{q}" in table:
            return table[f"onboard,{q}"]
        return next((v for k, v in table.items() if k.startswith("onboard")), None)
    return None


def accuracy_summary(
    rows: list[Mapping[str, Any]],
    table: Mapping[str, float] | None,
    metric: str | None,
    label: str | None = None,
) -> dict[str, Any]:
    """Both accuracy measures over the frames: ``mean`` (the paper's: every frame scores its
    configuration's accuracy) and ``in_time`` (a frame lost or past lat_max scores 0: this
    vehicle keeps no onboard result for a frame it sent; see :mod:`common.adaptation.in_time`).
    Frames whose configuration the profile gives no accuracy are left out of both, and counted.
    ``metric`` is the profile's metric's name, ``label`` what a person reads for it
    (:attr:`common.adaptation.profile.AccuracyMetric.label`; ``metric`` without one)."""
    scored = [
        (a, not r.get("lost") and not r.get("violation"))
        for r in rows
        if table is not None and (a := _frame_accuracy(r, table)) is not None
    ]
    acc = [a for a, _ in scored]
    return {
        "metric": metric,
        "label": label or metric,
        "mean": float(np.mean(acc)) if acc else None,
        "in_time": mean_in_time(acc, [ok for _, ok in scored], ZERO_RULE),
        "in_time_rule": ZERO_RULE.as_dict(),
        "scored_frames": len(scored),
        "unscored_frames": len(rows) - len(scored),
    }


def merge_accuracy(parts: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Several runs' :func:`accuracy_summary` blocks as one (means weighted by scored frames)."""
    blocks = list(parts)
    n = sum(b["scored_frames"] for b in blocks)

    def weighted(key: str) -> float | None:
        got = [(b[key], b["scored_frames"]) for b in blocks if b[key] is not None]
        return math.fsum(v * w for v, w in got) / n if got and n else None

    return {
        "metric": next((b["metric"] for b in blocks), None),
        "label": next((b.get("label") or b["metric"] for b in blocks), None),
        "mean": weighted("mean"),
        "in_time": weighted("in_time"),
        "in_time_rule": ZERO_RULE.as_dict(),
        "scored_frames": n,
        "unscored_frames": sum(b["unscored_frames"] for b in blocks),
    }


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarize(
    records: Iterable[Mapping[str, Any]],
    lat_max_ms: float,
    accuracy: Mapping[str, float] | None = None,
    accuracy_metric: str | None = None,
    accuracy_label: str | None = None,
) -> dict[str, Any]:
    """Frames, delivered, lost, violations, latency percentiles, selection shares, estimator error,
    and the accuracy (mean and in time, :func:`accuracy_summary`) from ``accuracy``, the profile's
    accuracy by configuration (:func:`config_accuracies`; without it both are ``None``), in the
    metric ``accuracy_metric`` (named ``accuracy_label`` for a person).

    ``delivered`` counts frames whose CPM reached the vehicle (hybrid replies, late ones included,
    and onboard runs); ``violations`` frames not done within ``lat_max_ms``; ``lost`` frames whose
    reply never came or said the cloud could not process them. Estimator error compares each
    frame's bandwidth estimate with the true bandwidth at its capture, where that is known.
    """
    rows = list(records)
    n = len(rows)
    delivered = [r for r in rows if not r.get("lost")]
    lat = [float(r["e2e_ms"]) for r in delivered if r.get("e2e_ms") is not None]
    configs = Counter(str(r.get("config")) for r in rows)
    err_abs, err_rel = [], []
    for r in rows:
        est, true = r.get("bw_estimate_mbps"), r.get("bw_true_mbps")
        if est is None or true is None or r.get("fallback"):
            continue
        err_abs.append(abs(est - true))
        if true > 0:
            err_rel.append(abs(est - true) / true)
    by_config: dict[str, dict[str, Any]] = {}
    for key in configs:
        sel = [r for r in delivered if str(r.get("config")) == key and r.get("e2e_ms") is not None]
        e2e = [float(r["e2e_ms"]) for r in sel]
        pred = [float(r["predicted_ms"]) for r in sel if r.get("predicted_ms") is not None]
        pairs = [
            (float(r["e2e_ms"]), float(r["predicted_ms"]))
            for r in sel
            if r.get("predicted_ms") is not None
        ]
        by_config[key] = {
            "frames": configs[key],
            "delivered": len(sel),
            "mean_e2e_ms": float(np.mean(e2e)) if e2e else None,
            "mean_predicted_ms": float(np.mean(pred)) if pred else None,
            "mean_abs_prediction_error_ms": float(np.mean([abs(a - b) for a, b in pairs]))
            if pairs
            else None,
        }
    return {
        "frames": n,
        "delivered": len(delivered),
        "lost": sum(1 for r in rows if r.get("lost")),
        "violations": sum(1 for r in rows if r.get("violation")),
        "late": sum(1 for r in rows if r.get("late")),
        "fallback_frames": sum(1 for r in rows if r.get("fallback")),
        "lat_max_ms": lat_max_ms,
        "latency_ms": {
            "p50": _pct(lat, 50),
            "p95": _pct(lat, 95),
            "max": max(lat) if lat else None,
            "mean": float(np.mean(lat)) if lat else None,
        },
        "selection": {k: v / n for k, v in sorted(configs.items())} if n else {},
        "by_config": by_config,
        "estimator_error": {
            "samples": len(err_abs),
            "mean_abs_mbps": float(np.mean(err_abs)) if err_abs else None,
            "mean_rel": float(np.mean(err_rel)) if err_rel else None,
            "rmse_mbps": math.sqrt(float(np.mean(np.square(err_abs)))) if err_abs else None,
        },
        "accuracy": accuracy_summary(rows, accuracy, accuracy_metric, accuracy_label),
    }
