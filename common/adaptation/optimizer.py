"""optPar: the paper's Algorithm 5 (``algo:hybrid_computation_parameter_optimization``).

``p_array`` is sorted by non-increasing accuracy (:func:`rank`). optPar walks it front to back and
returns the first configuration whose Equation-4 latency is within ``lat_max``; when none is, the one
with the lowest latency seen (the first of equals, since only a strictly lower latency replaces the
current minimum). By the paper's Theorem 1 the result is the highest-accuracy configuration within the
bound, or a minimum-latency one when none fits.

Tie-break among equal accuracies (made once, by :func:`rank`): lower bandwidth-independent latency
(local + cloud + downlink) first, then the smaller payload, then the profile's order. So among
equally accurate configurations that both fit, the one cheaper to compute is chosen.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from common.adaptation.latency import LatencyTable, LatencyTerms, lat_total

C = TypeVar("C", bound=LatencyTerms)


def rank(configs: Sequence[C]) -> list[C]:
    """The paper's ``pArray``: non-increasing accuracy, ties broken as the module docstring says."""
    indexed = list(enumerate(configs))
    indexed.sort(
        key=lambda ic: (
            -ic[1].accuracy,  # type: ignore[attr-defined]
            ic[1].local_ms + ic[1].cloud_ms + ic[1].downlink_ms,
            ic[1].payload_bits,
            ic[0],
        )
    )
    return [c for _, c in indexed]


def opt_par(p_array: Sequence[C], bw_up: float, bw_down: float | None, lat_max: float) -> C:
    """Algorithm 5, line by line."""
    if not p_array:
        raise ValueError("optPar needs a non-empty parameter array")
    lat_min = float("inf")
    lat_min_idx = 0
    for idx in range(len(p_array)):
        lat = lat_total(p_array[idx], bw_up, bw_down)
        if lat <= lat_max:
            return p_array[idx]
        elif lat < lat_min:
            lat_min = lat
            lat_min_idx = idx
    return p_array[lat_min_idx]


def opt_par_many(
    table: LatencyTable,
    bw_up: np.ndarray,
    bw_down: np.ndarray | None,
    lat_max: np.ndarray | float,
) -> np.ndarray:
    """Algorithm 5 for many decisions at once; ``table`` columns in ``p_array`` order.

    Returns the chosen column index for every (lat_max, bandwidth) pair: shape
    ``(len(lat_max), len(bw_up))`` (a scalar ``lat_max`` gives ``(len(bw_up),)``). Identical to
    calling :func:`opt_par` once per pair.
    """
    lat = table.totals(bw_up, bw_down)  # (m, n)
    lm = np.atleast_1d(np.asarray(lat_max, dtype=np.float64))
    feasible = lat[None, :, :] <= lm[:, None, None]  # (L, m, n)
    any_ok = feasible.any(axis=2)
    first_ok = feasible.argmax(axis=2)
    # np.argmin returns the first minimum, as the strict "<" of Algorithm 5 does; an all-inf row
    # gives 0, as Algorithm 5 does (latMinIdx is never updated).
    fallback = np.argmin(lat, axis=1)
    out = np.where(any_ok, first_ok, fallback[None, :])
    return out[0] if np.ndim(lat_max) == 0 else out
