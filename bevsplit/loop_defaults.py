"""The perception loop's defaults per profile, shared by ``bevsplit demo`` and ``bevsplit simulate``
(one source: the simulation's defaults are the paper-scale demo's).

The paper's regime (10 Hz, lat_max 100 ms) for its profile; the nano model on this CPU needs
seconds per frame (a 2 s period and bound). The estimator at 10 Hz is ``last``: each frame train's
goodput is within a few percent of the trace, while EWMA's 2 s half-life lags the trace's
second-by-second changes (simulated, paper profile, 120 s: per-frame e2e prediction error 3.7 %
with ``last``, 9.9 % with ``ewma``; violations 6 % against 25 %).
"""

from __future__ import annotations

from typing import Any

PAPER_LOOP: dict[str, Any] = {"period_ms": 100.0, "lat_max_ms": 100.0, "estimator": "last"}
NANO_LOOP: dict[str, Any] = {"period_ms": 2000.0, "lat_max_ms": 2000.0, "estimator": "ewma"}
#: The trained micro model (``--checkpoint micro-world``) on this CPU, chosen by simulation on its
#: measured profile (micro-world-cpu-onnx, docs/results/2026-12-24-training.md) so that the bound
#: bites: its compute is about 65 ms per frame on ONNX Runtime, its payloads 129-1,879 kB, so at
#: 4 Hz with a 250 ms bound over the Porto trace x 1.4 (mean 36.1 Mbit/s) the choice moves between
#: configurations as the bandwidth does; the conservative estimator keeps the violations low. The
#: scale was 1.2 first; live runs of the main job on the 2-core machine gave 5.0 and 5.5 %
#: violations there (the bound is 5 %), 2.1 % at 1.4 (docs/results/2026-12-24-main-job-and-engines.md).
MICRO_LOOP: dict[str, Any] = {
    "period_ms": 250.0,
    "lat_max_ms": 250.0,
    "estimator": "conservative",
    "accuracy_tolerance": 0.0,
}
#: The loop's defaults per shipped profile (others: :data:`NANO_LOOP`).
LOOPS: dict[str, dict[str, Any]] = {
    "paper": PAPER_LOOP,
    "micro-world-cpu-onnx": MICRO_LOOP,
    "micro-world-cpu": MICRO_LOOP,  # the same loop on the torch engine (about twice the head's time)
}
#: The scale of the default synthetic trace (the paper's Porto statistics) per shipped profile
#: (others: 4, for the nano model's megabyte frames of random weights).
TRACE_SCALES: dict[str, float] = {
    "paper": 1.0,
    "micro-world-cpu-onnx": 1.4,
    "micro-world-cpu": 1.4,
}
NANO_TRACE_SCALE = 4.0
