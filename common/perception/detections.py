"""3D detections in the ego frame: what the model outputs and what a CPM carries.

Conventions (used by the model, the CPM encoder and every report):

- ego frame: x forward, y left, z up, origin at the ego vehicle's reference point, metres;
- ``w`` is the box width (perpendicular to its heading), ``l`` its length (along the heading),
  ``h`` its height, metres, all positive;
- ``yaw`` is the heading of the box's length axis, radians, counter-clockwise from the ego x axis;
- ``vx``, ``vy``: velocity over ground in the ego frame, m/s;
- ``score`` in [0, 1]; ``label`` an index into :data:`CLASS_NAMES` (the nuScenes detection classes in
  BEVFormer's order).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
FIELDS: tuple[str, ...] = ("x", "y", "z", "w", "l", "h", "yaw", "vx", "vy", "score", "label")
#: A box's eight corners as the signs of its half length (x, along its heading), half width (y)
#: and half height (z): the bottom four counter-clockwise from the front left, then the top four
#: above them. Every drawing or projection of a box takes its corners in this order.
BOX_CORNER_SIGNS = np.array(
    [[1, -1, -1, 1, 1, -1, -1, 1], [1, 1, -1, -1, 1, 1, -1, -1], [-1, -1, -1, -1, 1, 1, 1, 1]]
)
#: The twelve edges between those corners: the bottom ring, the top ring, the four uprights.
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)
)  # fmt: skip


class DetectionError(ValueError):
    """A detection record is malformed (names the record and the field)."""


def label_index(label: str | int) -> int:
    """Class index of ``label``, given as a class name or an index."""
    if isinstance(label, bool):
        raise DetectionError(f"label must be a class name or index, got {label!r}")
    if isinstance(label, (int, np.integer)):
        if not 0 <= int(label) < len(CLASS_NAMES):
            raise DetectionError(f"label index {label} outside 0..{len(CLASS_NAMES) - 1}")
        return int(label)
    try:
        return CLASS_NAMES.index(str(label))
    except ValueError:
        raise DetectionError(
            f"unknown label {label!r}; expected one of {', '.join(CLASS_NAMES)}"
        ) from None


@dataclass(frozen=True)
class Detections:
    """N boxes as column arrays (float64 except ``labels``)."""

    centers: np.ndarray  # (N, 3) x, y, z
    sizes: np.ndarray  # (N, 3) w, l, h
    yaw: np.ndarray  # (N,)
    velocity: np.ndarray  # (N, 2) vx, vy
    scores: np.ndarray  # (N,)
    labels: np.ndarray  # (N,) int64

    def __post_init__(self) -> None:
        n = len(self.scores)
        shapes = {
            "centers": (n, 3),
            "sizes": (n, 3),
            "yaw": (n,),
            "velocity": (n, 2),
            "scores": (n,),
            "labels": (n,),
        }
        for name, shape in shapes.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise DetectionError(f"{name} has shape {got}, expected {shape}")

    def __len__(self) -> int:
        return len(self.scores)

    def where(self, keep: np.ndarray) -> Detections:
        """The boxes where ``keep`` (a boolean mask over them) is true, in their order."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != self.scores.shape:
            raise ValueError(f"mask of shape {keep.shape} for {len(self)} boxes")
        return Detections(**{f.name: getattr(self, f.name)[keep] for f in fields(self)})

    @classmethod
    def empty(cls) -> Detections:
        return cls(
            centers=np.zeros((0, 3)),
            sizes=np.zeros((0, 3)),
            yaw=np.zeros(0),
            velocity=np.zeros((0, 2)),
            scores=np.zeros(0),
            labels=np.zeros(0, dtype=np.int64),
        )

    def to_records(self) -> list[dict[str, Any]]:
        """One dict per box with the keys of :data:`FIELDS`; ``label`` as the class name."""
        out = []
        for i in range(len(self)):
            x, y, z = (float(v) for v in self.centers[i])
            w, ln, h = (float(v) for v in self.sizes[i])
            vx, vy = (float(v) for v in self.velocity[i])
            out.append(
                {
                    "x": x,
                    "y": y,
                    "z": z,
                    "w": w,
                    "l": ln,
                    "h": h,
                    "yaw": float(self.yaw[i]),
                    "vx": vx,
                    "vy": vy,
                    "score": float(self.scores[i]),
                    "label": CLASS_NAMES[int(self.labels[i])],
                }
            )
        return out

    @classmethod
    def from_records(cls, records: Iterable[Mapping[str, Any]]) -> Detections:
        """Inverse of :meth:`to_records`; ``label`` may be a name or an index.

        Raises :class:`DetectionError` naming the record index and field that is missing or not a
        finite number.
        """
        rows: list[list[float]] = []
        labels: list[int] = []
        for i, rec in enumerate(records):
            if not isinstance(rec, Mapping):
                raise DetectionError(f"detection {i}: expected an object, got {type(rec).__name__}")
            row = []
            for key in FIELDS[:-1]:
                if key not in rec:
                    raise DetectionError(f"detection {i}: missing field {key!r}")
                try:
                    value = float(rec[key])
                except (TypeError, ValueError):
                    raise DetectionError(
                        f"detection {i}: field {key!r} is not a number: {rec[key]!r}"
                    ) from None
                if not np.isfinite(value):
                    raise DetectionError(f"detection {i}: field {key!r} is not finite: {value}")
                row.append(value)
            if "label" not in rec:
                raise DetectionError(f"detection {i}: missing field 'label'")
            try:
                labels.append(label_index(rec["label"]))
            except DetectionError as exc:
                raise DetectionError(f"detection {i}: {exc}") from None
            rows.append(row)
        if not rows:
            return cls.empty()
        a = np.asarray(rows, dtype=np.float64)
        return cls(
            centers=a[:, 0:3],
            sizes=a[:, 3:6],
            yaw=a[:, 6],
            velocity=a[:, 7:9],
            scores=a[:, 9],
            labels=np.asarray(labels, dtype=np.int64),
        )
