"""One unsplit forward measurement of ``bevsplit bench model``, run in a subprocess of its own
(``python -m bevsplit.benchmarks.model_forward JSON``) so that its peak resident memory is the
model's and torch's, not the parent's (which also holds the plotting library)."""

from __future__ import annotations

import json
import sys
import time
from statistics import median
from typing import Any

import torch

from common.perception.model import build_model
from common.profiling.memory import peak_rss_mb


def forward_once(name: str, threads: int, repeats: int, slow_s: float) -> dict[str, Any]:
    """Run in a subprocess: build, then time unsplit forwards of the example input."""
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    model = build_model(name)
    build_s = time.perf_counter() - t0
    x = model.example_inputs(seed=0)
    t0 = time.perf_counter()
    dets = model(x)
    first = time.perf_counter() - t0
    times = [first]
    if first < slow_s:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            times.append(time.perf_counter() - t0)
    h, w = model.config.image_size
    return {
        "config": name,
        "threads": threads,
        "HxW": f"{h}x{w}",
        "forward_s": median(times),
        "runs": len(times),
        "first_s": first,
        "build_s": build_s,
        "peak_rss_MB": peak_rss_mb(),  # one subprocess per forward: its whole-life peak
        "boxes": len(dets),
    }


if __name__ == "__main__":  # the per-configuration forward subprocess
    args = json.loads(sys.argv[1])
    print(json.dumps(forward_once(args["name"], args["threads"], args["repeats"], args["slow_s"])))
