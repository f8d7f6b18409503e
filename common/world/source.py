"""Where camera frames come from: the rendered world (the default), noise, or a nuScenes dataroot.

- ``world``: a rendered world's dataroot (``--dataroot``), or by default the cached default world
  at the model's image size (:func:`common.world.cache.default_world`, rendered on first use);
- ``nuscenes``: a nuScenes dataroot (``--dataroot`` required);
- ``noise``: Gaussian images (the model's ``example_inputs``), for tests.

A world or nuScenes source reads through :class:`common.datasets.nuscenes.NuScenesSource`; its
frames carry their sample tokens, so their ground truth can be looked up.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.datasets.nuscenes import NuScenesSource, NuScenesSourceError

SOURCES: tuple[str, ...] = ("world", "noise", "nuscenes")


def check_source(source: str, dataroot: Path | None) -> None:
    """One line for a source that cannot work (before anything is loaded)."""
    if source not in SOURCES:
        raise NuScenesSourceError(
            f"--source must be one of {', '.join(SOURCES)}, got {str(source)[:40]!r}"
        )
    if source == "nuscenes" and dataroot is None:
        raise NuScenesSourceError("--source nuscenes needs --dataroot DIR (a nuScenes dataroot)")
    if source == "noise" and dataroot is not None:
        raise NuScenesSourceError(
            "--source noise takes no --dataroot (give --source world or nuscenes)"
        )
    if dataroot is not None and not Path(dataroot).is_dir():
        raise NuScenesSourceError(f"--dataroot {dataroot} is not a directory")


def resolve_dataroot(
    source: str,
    dataroot: Path | None,
    size_hw: tuple[int, int],
    progress: Callable[[int, int], None] | None = None,
    **world: Any,
) -> Path | None:
    """The dataroot frames come from (None for noise); renders the default world if need be."""
    check_source(source, dataroot)
    if source == "noise":
        return None
    if dataroot is not None:
        return Path(dataroot)
    from common.world.cache import default_world

    return default_world(size_hw, progress, **world)


def open_source(
    source: str,
    config: Any,
    dataroot: Path | None = None,
    *,
    split: str | None = None,
    max_frames: int | None = None,
    version: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    **world: Any,
) -> NuScenesSource | None:
    """The :class:`NuScenesSource` of a world or nuScenes source (None for noise)."""
    root = resolve_dataroot(source, dataroot, tuple(config.original_size), progress, **world)
    if root is None:
        return None
    try:
        return NuScenesSource(root, version, config=config, split=split, max_frames=max_frames)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        if isinstance(exc, NuScenesSourceError):
            raise
        raise NuScenesSourceError(
            f"--dataroot {root}: not a readable nuScenes dataroot ({exc})"
        ) from None
