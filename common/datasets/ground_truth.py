"""A sample's annotated boxes as :class:`~common.perception.detections.Detections` in the ego frame
of its LIDAR_TOP key frame (x forward, y left, z up): the frame the model's boxes come back in.

Boxes of categories outside the ten detection classes are left out, and so are boxes without
points (``num_lidar_pts + num_radar_pts == 0``), as the devkit's detection evaluation drops them.
Velocities are the devkit's (``box_velocity``: from the neighbouring annotations) turned into the
ego frame; a box whose instance has a single annotation has velocity 0. Scores are 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.datasets.nuscenes import LIDAR, pose_matrix, quaternion_yaw
from common.perception.detections import CLASS_NAMES, Detections


def detection_name(category: str) -> str | None:
    """The devkit's detection class of a nuScenes category (None for the others)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    return category_to_detection_name(category)


def ground_truth(nusc: Any, sample_token: str, *, with_empty: bool = False) -> Detections:
    """The sample's boxes in its LIDAR_TOP key frame's ego frame (see the module doc)."""
    return ground_truth_with_attributes(nusc, sample_token, with_empty=with_empty)[0]


def ground_truth_with_attributes(
    nusc: Any, sample_token: str, *, with_empty: bool = False
) -> tuple[Detections, tuple[str, ...]]:
    """:func:`ground_truth` and each box's attribute name ("" for none)."""
    sample = nusc.get("sample", sample_token)
    sd = nusc.get("sample_data", sample["data"][LIDAR])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    g2e = np.linalg.inv(pose_matrix(pose["translation"], pose["rotation"]))
    ego_yaw = quaternion_yaw(pose["rotation"])
    rows = []
    for tok in sample["anns"]:
        ann = nusc.get("sample_annotation", tok)
        name = detection_name(ann["category_name"])
        if name is None:
            continue
        if not with_empty and ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
            continue
        c = g2e[:3, :3] @ np.asarray(ann["translation"], np.float64) + g2e[:3, 3]
        v = np.asarray(nusc.box_velocity(tok)[:2], np.float64)
        v = np.zeros(2) if not np.all(np.isfinite(v)) else v
        v_ego = g2e[:2, :2] @ v
        yaw = quaternion_yaw(ann["rotation"]) - ego_yaw
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        attr = ""
        if ann["attribute_tokens"]:
            attr = nusc.get("attribute", ann["attribute_tokens"][0])["name"]
        rows.append((c, ann["size"], yaw, v_ego, CLASS_NAMES.index(name), attr))
    if not rows:
        return Detections.empty(), ()
    return Detections(
        centers=np.array([r[0] for r in rows]),
        sizes=np.array([r[1] for r in rows], np.float64),
        yaw=np.array([r[2] for r in rows]),
        velocity=np.array([r[3] for r in rows]),
        scores=np.ones(len(rows)),
        labels=np.array([r[4] for r in rows], np.int64),
    ), tuple(r[5] for r in rows)
