"""Ground truth of nuScenes samples in the frame the model predicts, as BEVFormer trains on it.

The head regresses boxes in the LIDAR_TOP frame of the sample (:mod:`common.perception.model.coder`
then maps them to the ego frame with ``lidar2ego``). BEVFormer's data converter
(``tools/data_converter/nuscenes_converter.py`` with mmdet3d 0.x) and its training pipeline give,
per sample:

- the annotation boxes moved from the global frame into the LiDAR frame of the LIDAR_TOP key frame
  (its ego pose, then its calibration): centre, size (w, l, h), and ``yaw = -heading - pi/2`` with
  ``heading`` the length axis' direction there (the devkit's ``quaternion_yaw``);
- the velocity from the devkit's ``box_velocity`` (global, from the neighbouring annotations; NaN
  where it cannot be estimated, which mmdet3d's dataset sets to 0), rotated into the LiDAR frame;
- the class from the devkit's ``category_to_detection_name``; other categories are dropped
  (``ObjectNameFilter``);
- only boxes with ``num_lidar_pts + num_radar_pts > 0`` (``use_valid_flag=True``) and whose centre
  lies strictly inside the point-cloud range in x and y (``ObjectRangeFilter``: mmdet3d's
  ``in_range_bev``).

The box centre stays the gravity centre (what the head regresses; upstream's ``loss`` takes
``gt_bboxes.gravity_center``). :func:`lidar_frame_boxes` and :func:`keep_mask` are pure;
:func:`sample_ground_truth` and :class:`NuScenesTrainData` read the dataset through the devkit.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from common.datasets.nuscenes import (
    LIDAR,
    NuScenesSource,
    NuScenesSourceError,
    pose_matrix,
    quaternion_matrix,
)
from common.perception.detections import CLASS_NAMES
from common.perception.training.data import GroundTruth, TrainSample


def lidar_frame_boxes(
    centers: np.ndarray,
    sizes: np.ndarray,
    rotations: np.ndarray,
    velocities: np.ndarray,
    lidar2global: np.ndarray,
) -> np.ndarray:
    """Global boxes -> (N, 9) LiDAR-frame rows ``x, y, z, w, l, h, yaw, vx, vy`` (module doc).

    ``centers`` (N, 3), ``sizes`` (N, 3) w/l/h, ``rotations`` (N, 4) quaternions (w, x, y, z),
    ``velocities`` (N, 2) global x/y (NaN -> 0), ``lidar2global`` the 4x4 of the key frame
    (ego pose @ LiDAR calibration)."""
    t = np.asarray(lidar2global, dtype=np.float64)
    rot, trans = t[:3, :3], t[:3, 3]
    n = len(centers)
    out = np.zeros((n, 9))
    if n == 0:
        return out
    out[:, 0:3] = (np.asarray(centers, np.float64) - trans) @ rot
    out[:, 3:6] = np.asarray(sizes, np.float64)
    for i, q in enumerate(np.asarray(rotations, np.float64)):
        axis = rot.T @ quaternion_matrix(q)[:, 0]  # the length axis in the LiDAR frame
        out[i, 6] = -math.atan2(axis[1], axis[0]) - math.pi / 2
    vel = np.nan_to_num(np.asarray(velocities, np.float64)[:, :2], nan=0.0)
    vel3 = np.concatenate([vel, np.zeros((n, 1))], 1)
    out[:, 7:9] = (vel3 @ rot)[:, :2]
    return out


def keep_mask(boxes: np.ndarray, valid: np.ndarray, pc_range) -> np.ndarray:
    """Which boxes train: valid (points > 0) and centred strictly inside the range in x and y."""
    x, y = boxes[:, 0], boxes[:, 1]
    inside = (x > pc_range[0]) & (y > pc_range[1]) & (x < pc_range[3]) & (y < pc_range[4])
    return np.asarray(valid, bool) & inside


def sample_ground_truth(nusc, sample_token: str, pc_range) -> GroundTruth:
    """The ground truth of one sample (see the module doc)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    sample = nusc.get("sample", sample_token)
    if LIDAR not in sample["data"]:
        raise NuScenesSourceError(f"sample {sample_token}: no {LIDAR} key frame")
    sd = nusc.get("sample_data", sample["data"][LIDAR])
    calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    lidar2global = pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(
        calib["translation"], calib["rotation"]
    )
    rows: dict[str, list] = {k: [] for k in ("c", "s", "q", "v", "valid", "label")}
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        name = category_to_detection_name(ann["category_name"])
        if name is None:
            continue
        rows["c"].append(ann["translation"])
        rows["s"].append(ann["size"])
        rows["q"].append(ann["rotation"])
        rows["v"].append(nusc.box_velocity(token)[:2])
        rows["valid"].append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]) > 0)
        rows["label"].append(CLASS_NAMES.index(name))
    if not rows["label"]:
        return GroundTruth(np.zeros((0, 9)), np.zeros(0, np.int64))
    boxes = lidar_frame_boxes(
        np.array(rows["c"]), np.array(rows["s"]), np.array(rows["q"]), np.array(rows["v"]),
        lidar2global,
    )  # fmt: skip
    keep = keep_mask(boxes, np.array(rows["valid"]), pc_range)
    return GroundTruth(boxes[keep], np.array(rows["label"], np.int64)[keep])


class NuScenesTrainData:
    """A :class:`~common.perception.training.data.TrainData` over a :class:`NuScenesSource`:
    its frames (images prepared for the model configuration) with their ground truth."""

    def __init__(self, source: NuScenesSource) -> None:
        self.source = source
        self._tokens = source.selection  # (sample token, scene name, index in scene)
        if not self._tokens:
            raise NuScenesSourceError(f"no samples selected in {source.dataroot}")
        if not self.source.nusc.sample_annotation:
            raise NuScenesSourceError(
                f"{source.dataroot} has no annotations (sample_annotation.json is empty): "
                "nothing to train on"
            )

    def __len__(self) -> int:
        return len(self._tokens)

    def position(self, i: int) -> tuple[str, int]:
        _, scene, index = self._tokens[i]
        return scene, index

    def sample(self, i: int) -> TrainSample:
        token, scene, index = self._tokens[i]
        frame = self.source.frame_at(i)
        targets = sample_ground_truth(self.source.nusc, token, self.source.config.pc_range)
        return TrainSample(frame.inputs, targets, scene, index, token)

    def count_boxes(self) -> int:
        """Ground-truth boxes over the selection (reads annotations only, no images)."""
        pcr = self.source.config.pc_range
        return sum(len(sample_ground_truth(self.source.nusc, t, pcr)) for t, _, _ in self._tokens)

    def describe(self) -> dict[str, Any]:
        nusc = self.source.nusc
        return {
            "source": "nuscenes",
            "dataroot": str(Path(self.source.dataroot).resolve()),
            "version": nusc.version,
            "samples": len(self._tokens),
            "scenes": sorted({s for _, s, _ in self._tokens}),
        }
