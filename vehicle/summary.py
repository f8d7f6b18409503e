"""The exit summary of a vehicle run, from its telemetry lines (pure)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarize(records: Iterable[Mapping[str, Any]], lat_max_ms: float) -> dict[str, Any]:
    """Frames, delivered, lost, violations, latency percentiles, selection shares, estimator error.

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
    }
