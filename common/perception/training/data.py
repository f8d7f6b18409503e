"""What the training loop consumes: frames with their ground truth, in scene order.

:class:`GroundTruth` holds one sample's boxes as BEVFormer trains on them (mmdet3d 0.x's
``LiDARInstance3DBoxes`` of the LIDAR_TOP key frame, with the gravity centre, as upstream's
``loss`` builds ``gt_bboxes_list``): (N, 9) float64 rows ``x, y, z, w, l, h, yaw, vx, vy`` with
the centre in metres in the LiDAR frame, sizes in metres, ``yaw = -heading - pi/2`` (mmdet3d 0.x;
``heading`` the length axis' direction in the LiDAR frame, see :mod:`common.perception.model.coder`)
and the velocity in the LiDAR frame; labels index :data:`common.perception.detections.CLASS_NAMES`.

A :class:`TrainData` lists its samples scene by scene, in time order within each scene, so that the
frames before sample ``i`` in its scene are ``i - 1, i - 2, ...`` (``position(i)`` says which scene
and where in it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from common.perception.model.inputs import ModelInputs

BOX_DIMS = 9  # x, y, z, w, l, h, yaw, vx, vy


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """One sample's boxes (N, 9) and labels (N,) in the model's frame (see the module doc)."""

    boxes: np.ndarray
    labels: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, BOX_DIMS)
        labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if len(boxes) != len(labels):
            raise ValueError(f"{len(boxes)} boxes but {len(labels)} labels")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "labels", labels)

    def __len__(self) -> int:
        return len(self.labels)


@dataclass(frozen=True, eq=False)
class TrainSample:
    """One key frame ready for the model (unbatched inputs) and its ground truth."""

    inputs: ModelInputs
    targets: GroundTruth
    scene: str
    index_in_scene: int
    token: str = ""


class TrainData(Protocol):
    """Samples in scene order (see the module doc)."""

    def __len__(self) -> int: ...

    def sample(self, i: int) -> TrainSample:
        """Sample ``i``: images, metadata and ground truth."""
        ...

    def position(self, i: int) -> tuple[str, int]:
        """(scene name, index within the scene) of sample ``i``, without reading its images."""
        ...

    def describe(self) -> dict[str, Any]:
        """Where the samples come from, for a checkpoint's ``meta`` (JSON-safe)."""
        ...


@dataclass
class InMemoryData:
    """A :class:`TrainData` over a list of samples (tests, and small synthetic sets)."""

    samples: list[TrainSample]
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.samples)

    def sample(self, i: int) -> TrainSample:
        return self.samples[i]

    def position(self, i: int) -> tuple[str, int]:
        s = self.samples[i]
        return s.scene, s.index_in_scene

    def describe(self) -> dict[str, Any]:
        return {"source": "in-memory", "samples": len(self.samples), **self.info}
