"""Where the vehicle's camera frames come from: endless synthetic six-camera scenes, or the samples
of a nuScenes dataroot in a loop."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from common.datasets.nuscenes import NuScenesSource


def synthetic_frames(model: Any, seed: int, scene: str) -> Iterator[Any]:
    """Endless synthetic six-camera scenes: new images and pose every frame (``seed + i``)."""
    i = 0
    while True:
        inputs = model.example_inputs(seed=seed + i)
        yield replace(inputs, meta=replace(inputs.meta, scene_token=scene))
        i += 1


def nuscenes_frames(model: Any, dataroot: Path, version: str | None) -> Iterator[Any]:
    """The dataroot's samples as model inputs, over and over."""
    src = NuScenesSource(dataroot, version, model.config)
    while True:
        for f in src:
            yield f.inputs
