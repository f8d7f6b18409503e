"""Benchmark of the world renderer: six-camera samples (images and instance masks) per second at
the asked image sizes, and a whole dataroot written end to end (JPEGs, visibility, tables).

Target (issue 17): a 2,000-sample dataroot in at most 5 minutes on a 2-core machine, that is at
least 6.7 samples/s end to end with two workers. The end-to-end row includes each worker's start
(the city's meshes, the renderer and the fill factors: a few seconds), so a small dataroot
understates the rate of a large one.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bevsplit.benchmarks.report import emit
from common.world.build import WorldOptions, render_world
from common.world.city import City
from common.world.render import Renderer
from common.world.scene import make_scene

TARGET_SAMPLES_PER_S = 2000 / 300


def run(
    json_out: Path | None = None,
    sizes: tuple[tuple[int, int], ...] = ((252, 448), (450, 800)),
    samples: int = 20,
    dataroot_scenes: int = 8,
    dataroot_samples: int = 40,
    workers: int = 2,
) -> list[dict]:
    rows: list[dict] = []
    city = City(0)
    scene = make_scene(city, 0, 0, samples)
    for size in sizes:
        r = Renderer(city, size)
        r.set_scene(scene)
        r.render(0)  # the first frame compiles shaders and uploads the city
        times = []
        for k in range(samples):
            t0 = time.perf_counter()
            r.render(k)
            times.append(time.perf_counter() - t0)
        r.close()
        med = statistics.median(times)
        rows.append(
            {
                "benchmark": f"render six cameras + masks, {size[0]}x{size[1]}",
                "samples": samples,
                "ms_per_sample": med * 1e3,
                "samples_per_s": 1.0 / med,
                "target": "",
            }
        )
    tmp = Path(tempfile.mkdtemp(prefix="bevsplit-bench-world-"))
    try:
        opts = WorldOptions(
            out=tmp / "world", scenes=dataroot_scenes, samples_per_scene=dataroot_samples,
            seed=0, image_size=sizes[0], workers=workers,
        )  # fmt: skip
        info = render_world(opts)
        total = info["samples"]
        rate = total / info["wall_s"]
        rows.append(
            {
                "benchmark": f"dataroot end to end, {sizes[0][0]}x{sizes[0][1]}, {workers} workers",
                "samples": total,
                "ms_per_sample": info["wall_s"] / total * 1e3,
                "samples_per_s": rate,
                "target": f">= {TARGET_SAMPLES_PER_S:.1f} (2,000 in 5 min)",
            }
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    emit("world renderer (issue 17)", rows, json_out, {"wall_2000_samples_s": 2000 / rate})
    return rows
