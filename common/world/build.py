"""Render a world into a nuScenes dataroot: scenes in worker processes, tables joined in order.

``render_world`` writes into ``<out>.partial-<pid>`` and renames it to ``out`` only when every
table, image and file is written, so an interrupted render leaves nothing that looks complete.
Each worker builds the city and its renderer once and then renders whole scenes; a scene depends
only on the world seed and its index, so any number of workers gives the same files.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from common.world.city import City
from common.world.render import Renderer
from common.world.rig import CAMERAS, LIDAR_TOP, intrinsic_for
from common.world.scene import ANNOTATION_RANGE, make_scene
from common.world.visibility import (
    box_corners,
    global_to_camera,
    pixel_counts,
    project_box,
)
from common.world.writer import (
    MAP_RESOLUTION,
    can_bus_messages,
    image_name,
    map_mask,
    scene_rows,
    static_rows,
    write_json,
    write_tables,
)

JPEG_QUALITY = 90
WORLD_FILE = "world.json"


class WorldError(ValueError):
    """Options that cannot make a world (the message names the option and the fix)."""


@dataclass(frozen=True)
class WorldOptions:
    out: Path
    scenes: int = 10
    samples_per_scene: int = 40
    seed: int = 0
    image_size: tuple[int, int] = (252, 448)  # (H, W)
    workers: int = 2
    name: str = "world"
    force: bool = False

    @property
    def version(self) -> str:
        return f"v1.0-{self.name}"


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` -> (H, W)."""
    try:
        h, w = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise WorldError(
            f"--image-size must be HxW such as 252x448, got {str(text)[:40]!r}"
        ) from None
    if not (16 <= h <= 2160 and 16 <= w <= 3840):
        raise WorldError(f"--image-size {h}x{w} is out of range (16x16 to 2160x3840)")
    return h, w


def splits(names: list[str]) -> dict[str, list[str]]:
    """world_train / world_val: every fifth scene is held out (the last one when fewer than 5)."""
    val = names[-1:] if len(names) < 5 else names[4::5]
    return {"world_train": [n for n in names if n not in val], "world_val": val}


# --- worker -------------------------------------------------------------------------------------

_STATE: dict[str, Any] = {}


def _init(seed: int, size_hw: tuple[int, int], root: str) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe: one thread per worker process

    city = City(seed)
    renderer = Renderer(city, size_hw, seed=seed)
    _STATE.update(
        city=city,
        renderer=renderer,
        fill=renderer.fill_factors(),
        seed=seed,
        size=size_hw,
        root=Path(root),
    )


def visible_fractions(
    scene, k: int, pixels: np.ndarray, fill: dict[str, float], size_hw
) -> np.ndarray:
    """Visible fraction of every agent at key frame ``k`` (see :mod:`common.world.visibility`)."""
    out = np.zeros(len(scene.agents))
    g2c = [global_to_camera(scene.ego_xy[k], scene.ego_yaw[k], c) for c in range(len(CAMERAS))]
    ks = [intrinsic_for(cam, size_hw) for cam in CAMERAS]
    for a in scene.agents:
        if np.hypot(*(a.xy[k] - scene.ego_xy[k])) > ANNOTATION_RANGE:
            continue
        corners = box_corners(a.centre(k), a.size, float(a.yaw[k]))
        area = sum(project_box(corners, g2c[c], ks[c], size_hw)[0] for c in range(len(CAMERAS)))
        if area > 0:
            out[a.index] = min(1.0, float(pixels[:, a.index].sum()) / (area * fill[a.name]))
    return out


def render_scene(index: int, samples: int) -> dict[str, Any]:
    """Render scene ``index`` into the partial dataroot; return its table rows."""
    from PIL import Image  # Pillow: bench's and world's options (--help) import this module

    st = _STATE
    scene = make_scene(st["city"], st["seed"], index, samples)
    r = st["renderer"]
    r.set_scene(scene)
    n_agents = len(scene.agents)
    pixels = np.zeros((samples, n_agents), np.int64)
    visible = np.zeros((samples, n_agents))
    root: Path = st["root"]
    for k in range(samples):
        frame = r.render(k)
        counts = pixel_counts(frame.masks, n_agents)
        pixels[k] = counts.sum(0)
        visible[k] = visible_fractions(scene, k, counts, st["fill"], st["size"])
        for c, cam in enumerate(CAMERAS):
            path = root / image_name(scene, cam.channel, k)
            Image.fromarray(frame.images[c]).save(path, format="JPEG", quality=JPEG_QUALITY)
        (root / image_name(scene, LIDAR_TOP.channel, k)).write_bytes(b"")
    write_json(root / "can_bus" / f"{scene.name}_pose.json", can_bus_messages(scene))
    return scene_rows(st["seed"], scene, st["size"], pixels, visible) | {
        "_name": scene.name,
        "_samples": samples,
    }


# --- driver --------------------------------------------------------------------------------------


def render_world(
    opts: WorldOptions, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Write the world of ``opts``; returns its description (also ``<out>/world.json``)."""
    if opts.scenes < 1:
        raise WorldError(f"--scenes must be at least 1, got {opts.scenes}")
    if opts.samples_per_scene < 2:
        raise WorldError(f"--samples-per-scene must be at least 2, got {opts.samples_per_scene}")
    if opts.workers < 1:
        raise WorldError(f"--workers must be at least 1, got {opts.workers}")
    if not opts.name.replace("-", "").replace("_", "").isalnum():
        raise WorldError(f"--name must be letters, digits, - or _, got {opts.name[:40]!r}")
    out = Path(opts.out)
    if out.exists() and not opts.force and (not out.is_dir() or any(out.iterdir())):
        raise WorldError(f"{out} exists and is not empty; choose another --out or give --force")
    partial = out.with_name(f"{out.name}.partial-{os.getpid()}")
    if partial.exists():
        shutil.rmtree(partial)
    start = time.perf_counter()
    try:
        for ch in (LIDAR_TOP.channel, *(c.channel for c in CAMERAS)):
            (partial / "samples" / ch).mkdir(parents=True, exist_ok=True)
        (partial / "can_bus").mkdir(parents=True)
        tables = static_rows(opts.seed, opts.image_size)
        names: list[str] = []
        total = opts.scenes * opts.samples_per_scene
        done = 0
        workers = min(opts.workers, opts.scenes)
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init,
            initargs=(opts.seed, opts.image_size, str(partial)),
        )  # fmt: skip
        try:
            results = pool.map(
                render_scene, range(opts.scenes), [opts.samples_per_scene] * opts.scenes
            )
            for rows in results:
                names.append(rows.pop("_name"))
                done += rows.pop("_samples")
                for key, value in rows.items():
                    tables.setdefault(key, []).extend(value)
                if progress is not None:
                    progress(done, total)
        except BaseException:
            # Interrupted or failed: stop at once rather than render the scenes still queued.
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
        version = partial / opts.version
        write_tables(version, tables)
        write_json(version / "splits.json", splits(names))
        from PIL import Image  # as in render_scene

        city = City(opts.seed)
        (partial / "maps").mkdir()
        Image.fromarray(map_mask(city), mode="L").save(partial / tables["map"][0]["filename"])
        info = {
            "format": "nuScenes v1.0 (read with nuscenes-devkit)",
            "version": opts.version,
            "seed": opts.seed,
            "scenes": opts.scenes,
            "samples_per_scene": opts.samples_per_scene,
            "samples": total,
            "annotations": len(tables["sample_annotation"]),
            "image_size": list(opts.image_size),
            "splits": {k: len(v) for k, v in splits(names).items()},
            "renderer": _renderer_version(),
            "map_resolution_m": MAP_RESOLUTION,
            "num_lidar_pts": "visible pixels of the box's agent over the six cameras (no LiDAR)",
        }
        write_json(partial / WORLD_FILE, info)
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    info["wall_s"] = round(time.perf_counter() - start, 2)
    return info


def _renderer_version() -> str:
    try:
        return f"panda3d {metadata.version('panda3d')} (p3headlessgl)"
    except Exception:
        return "panda3d"


def read_world_info(dataroot: Path) -> dict[str, Any] | None:
    """The ``world.json`` of a rendered dataroot, or None for another dataroot."""
    p = Path(dataroot) / WORLD_FILE
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None
