"""Fidelity of a split configuration to the unsplit fp32 model (an accuracy proxy, not NDS).

Without nuScenes ground truth and trained weights, what can be measured is how far a configuration
(split, precision, clipping, compression) moves the model's output away from the unsplit fp32 model
on the same inputs:

- :func:`box_agreement`: the share of the reference's top-``k`` boxes (by score) that the
  configuration reproduces: a box of the same class whose centre is within ``radius_m``, among the
  configuration's own top-``k``, each matched at most once (greedy, nearest first). 1.0 means the
  same boxes.
- :func:`relative_error`: ``||a - b|| / ||b||`` of two tensors (e.g. the BEV features).
"""

from __future__ import annotations

import numpy as np

from common.perception.detections import Detections

PROXY_NAME = "proxy:box-agreement"
PROXY_DESCRIPTION = (
    "fidelity to the unsplit fp32 model on the same inputs, not detection accuracy: the share of "
    "its top-{k} boxes (by score) that the configuration reproduces (same class, centre within "
    "{r:g} m, among its own top-{k}), averaged over the profiled frames; 1.0 = the same boxes"
)


def _top(d: Detections, k: int) -> np.ndarray:
    return np.argsort(-d.scores, kind="stable")[:k]


def box_agreement(ref: Detections, got: Detections, k: int = 100, radius_m: float = 1.0) -> float:
    ri, gi = _top(ref, k), _top(got, k)
    if len(ri) == 0:
        return 1.0 if len(gi) == 0 else 0.0
    rc, gc = ref.centers[ri, :2], got.centers[gi, :2]
    dist = np.linalg.norm(rc[:, None, :] - gc[None, :, :], axis=2)
    same = ref.labels[ri][:, None] == got.labels[gi][None, :]
    dist = np.where(same & (dist <= radius_m), dist, np.inf)
    matched = 0
    used_r = np.zeros(len(ri), bool)
    used_g = np.zeros(len(gi), bool)
    for flat in np.argsort(dist, axis=None, kind="stable"):
        r, g = divmod(int(flat), len(gi))
        if not np.isfinite(dist[r, g]):
            break
        if used_r[r] or used_g[g]:
            continue
        used_r[r] = used_g[g] = True
        matched += 1
    return matched / len(ri)


def relative_error(a, b) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    denom = float(np.linalg.norm(b))
    return float(np.linalg.norm(a - b)) / denom if denom > 0 else float(np.linalg.norm(a))
