"""The default world: rendered on first use and kept under the user's cache folder.

``default_world(size_hw)`` returns a dataroot of :data:`DEFAULT_SCENES` scenes of
:data:`DEFAULT_SAMPLES` key frames at the asked image size (seed :data:`DEFAULT_SEED`), rendering it
the first time into ``$XDG_CACHE_HOME/bevsplit/worlds/`` (``~/.cache`` by default; ``BEVSPLIT_CACHE``
moves it) with a progress bar. A lock file makes concurrent first uses render it once. The folder
name carries :data:`WORLD_FORMAT`, which changes whenever the world's content would, so a stale
cache is never read.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable
from pathlib import Path

from common.world.build import WorldOptions, read_world_info, render_world

WORLD_FORMAT = 3  # bump when a change to the world's code changes what a seed renders
DEFAULT_SEED = 7
DEFAULT_SCENES = 4
DEFAULT_SAMPLES = 40


def cache_root() -> Path:
    if os.environ.get("BEVSPLIT_CACHE"):
        return Path(os.environ["BEVSPLIT_CACHE"]) / "worlds"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "bevsplit" / "worlds"


def default_world(
    size_hw: tuple[int, int],
    progress: Callable[[int, int], None] | None = None,
    *,
    scenes: int = DEFAULT_SCENES,
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    workers: int = 2,
) -> Path:
    """The cached world's dataroot at ``size_hw`` = (H, W), rendered first if need be."""
    h, w = size_hw
    root = cache_root()
    out = root / f"world-f{WORLD_FORMAT}-s{seed}-{scenes}x{samples}-{h}x{w}"
    if read_world_info(out) is not None:
        return out
    root.mkdir(parents=True, exist_ok=True)
    with (root / f".{out.name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be rendering it: wait for it
        if read_world_info(out) is None:
            opts = WorldOptions(out=out, scenes=scenes, samples_per_scene=samples, seed=seed,
                                image_size=(h, w), workers=workers, force=True)  # fmt: skip
            render_world(opts, progress)
    return out
