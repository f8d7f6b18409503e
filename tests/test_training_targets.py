"""Ground truth in the model's frame, from a generated nuScenes dataroot, and custom splits.

The frame conventions are checked by a round trip: each sample's ground-truth boxes, written as
the head's output (the normalised code per box, a confident logit for its class) and decoded by
the model's coder into ego-frame detections, must score NDS 1 with the devkit.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from nuscenes_fixture import OBJECTS, make_nuscenes_dataroot

from common.datasets.nuscenes import NuScenesSource, NuScenesSourceError
from common.datasets.targets import keep_mask, lidar_frame_boxes
from common.perception.detections import CLASS_NAMES
from common.perception.model import get_config
from common.perception.model.coder import decode
from common.perception.model.configs import PC_RANGE
from common.perception.training.assigner import normalize_bbox

CONFIG = get_config("test").replace(original_size=(54, 96))


def _yaw_q(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def test_lidar_frame_boxes_geometry():
    """Ego at (100, 50) heading +y (global); LiDAR 1 m ahead, rotated -90 deg (x right, y
    forward). A box 10 m ahead of the ego, heading +y, moving at 5 m/s along +y, lies 9 m along
    the LiDAR's y, with heading +y there (yaw_mm = -pi/2 - pi/2 = -pi) and velocity (0, 5)."""
    ego = np.eye(4)
    ego[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    ego[:3, 3] = [100, 50, 0]
    lidar = np.eye(4)
    lidar[:3, :3] = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    lidar[:3, 3] = [1, 0, 1.8]
    row = lidar_frame_boxes(
        np.array([[100.0, 60.0, 1.0]]), np.array([[2.0, 4.5, 1.6]]),
        np.array([_yaw_q(math.pi / 2)]), np.array([[0.0, 5.0]]), ego @ lidar,
    )[0]  # fmt: skip
    np.testing.assert_allclose(row[:3], [0.0, 9.0, -0.8], atol=1e-12)
    np.testing.assert_allclose(row[3:6], [2.0, 4.5, 1.6])
    assert (row[6] + math.pi + math.pi) % (2 * math.pi) - math.pi == pytest.approx(0, abs=1e-12)
    np.testing.assert_allclose(row[7:9], [0.0, 5.0], atol=1e-12)
    nan = lidar_frame_boxes(
        np.zeros((1, 3)), np.ones((1, 3)), np.array([_yaw_q(0)]), np.full((1, 2), np.nan), ego
    )
    assert np.all(nan[:, 7:9] == 0)  # mmdet3d sets an unknown velocity to 0


def test_keep_mask_range_is_strict_and_needs_points():
    boxes = np.zeros((4, 9))
    boxes[:, 0] = [0.0, 51.2, 51.1, -51.19]
    valid = np.array([True, True, True, False])
    assert keep_mask(boxes, valid, PC_RANGE).tolist() == [True, False, True, False]


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed")
    return make_nuscenes_dataroot(tmp_path_factory.mktemp("nuscenes"), num_samples=3)


def _data(info, **kw):
    from common.datasets.targets import NuScenesTrainData

    return NuScenesTrainData(NuScenesSource(info.dataroot, info.version, CONFIG, **kw))


def _as_detections(data) -> dict:
    """Each sample's ground truth written as the head's output and decoded by the coder."""
    detections = {}
    for i in range(len(data)):
        s = data.sample(i)
        gt = s.targets
        assert sorted(gt.labels.tolist()) == list(range(10))  # one box of every class
        codes = normalize_bbox(torch.from_numpy(gt.boxes).float())[None]
        logits = torch.full((1, len(gt), 10), -20.0)
        logits[0, torch.arange(len(gt)), torch.from_numpy(gt.labels)] = 5.0
        cfg = CONFIG.replace(max_num=len(gt))
        detections[s.token] = decode(logits, codes, cfg, [s.inputs.meta.lidar2ego])[0]
    return detections


def test_ground_truth_round_trips_to_nds_one(fixture_root):
    from common.datasets.nds import evaluate_nds

    info = fixture_root
    data = _data(info)
    res = evaluate_nds(data.source.nusc, _as_detections(data))
    assert res.num_ground_truth == 30
    assert res.mean_ap == pytest.approx(1.0, abs=1e-9)
    for metric in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        assert res.tp_errors[metric] == pytest.approx(0.0, abs=1e-4), metric
    assert res.nds == pytest.approx(1.0, abs=1e-4)


def test_ground_truth_values_of_a_moving_car(fixture_root):
    """The car moves at (6, 2) m/s globally: the box velocity (devkit) rotated into the LiDAR
    frame, and its size and class as annotated."""
    info = fixture_root
    data = _data(info)
    s = data.sample(1)
    car = s.targets.boxes[list(s.targets.labels).index(CLASS_NAMES.index("car"))]
    spec = next(o for o in OBJECTS if o.detection_name == "car")
    pose, calib = info.lidar_poses[1], info.lidar_calib
    lidar2global = pose.matrix() @ calib.matrix()
    v = lidar2global[:3, :3].T @ np.array([*spec.velocity, 0.0])
    np.testing.assert_allclose(car[7:9], v[:2], atol=1e-9)
    np.testing.assert_allclose(car[3:6], spec.size)
    assert np.hypot(*car[7:9]) == pytest.approx(np.hypot(*spec.velocity))


def test_invalid_and_unknown_boxes_are_dropped(fixture_root, tmp_path):
    root = tmp_path / "edited"
    shutil.copytree(fixture_root.dataroot, root)
    table = root / fixture_root.version / "sample_annotation.json"
    anns = json.loads(table.read_text())
    first = fixture_root.sample_tokens[0]
    mine = [a for a in anns if a["sample_token"] == first]
    mine[0]["num_lidar_pts"] = 0  # no points: dropped (use_valid_flag)
    mine[1]["translation"][0] += 500.0  # outside the range: dropped
    table.write_text(json.dumps(anns))
    cats = root / fixture_root.version / "category.json"
    rows = json.loads(cats.read_text())
    for r in rows:
        if r["name"] == "vehicle.bicycle":
            r["name"] = "static_object.bicycle_rack"  # no detection class: dropped
    cats.write_text(json.dumps(rows))
    from common.datasets.nds import load_nuscenes
    from common.datasets.targets import sample_ground_truth

    nusc = load_nuscenes(root, fixture_root.version)
    gt = sample_ground_truth(nusc, first, PC_RANGE)
    assert len(gt) == 7
    assert CLASS_NAMES.index("bicycle") not in gt.labels.tolist()


def test_custom_splits(fixture_root, tmp_path):
    root = tmp_path / "world"
    shutil.copytree(fixture_root.dataroot, root)
    splits = root / fixture_root.version / "splits.json"
    name = fixture_root.scene_name
    splits.write_text(json.dumps({"world_train": [name], "world_val": [name], "world_none": []}))
    src = NuScenesSource(root, fixture_root.version, CONFIG, split="world_train")
    assert len(src) == 3
    with pytest.raises(NuScenesSourceError, match="no scene of split 'world_none'"):
        NuScenesSource(root, fixture_root.version, CONFIG, split="world_none")
    with pytest.raises(NuScenesSourceError, match=r"unknown split 'world_test'.*world_train"):
        NuScenesSource(root, fixture_root.version, CONFIG, split="world_test")
    assert len(NuScenesSource(root, fixture_root.version, CONFIG, split="mini_val")) == 3
    with pytest.raises(
        NuScenesSourceError, match=r"unknown split 'world_train'.*no .*splits\.json"
    ):
        NuScenesSource(fixture_root.dataroot, fixture_root.version, CONFIG, split="world_train")


def test_a_dataroot_without_annotations_is_refused(fixture_root, tmp_path):
    root = tmp_path / "bare"
    shutil.copytree(fixture_root.dataroot, root)
    (root / fixture_root.version / "sample_annotation.json").write_text("[]")
    (root / fixture_root.version / "instance.json").write_text("[]")
    from common.datasets.nds import load_nuscenes
    from common.datasets.targets import NuScenesTrainData

    nusc = load_nuscenes(root, fixture_root.version)
    with pytest.raises(NuScenesSourceError, match="no annotations"):
        NuScenesTrainData(NuScenesSource(root, fixture_root.version, CONFIG, nusc=nusc))


def test_nds_on_a_custom_split(fixture_root, tmp_path):
    """The devkit's DetectionEval on a split of splits.json, as the rendered world's world_val."""
    from common.datasets.nds import NdsInputError, evaluate_nds
    from common.datasets.targets import NuScenesTrainData

    root = tmp_path / "world"
    shutil.copytree(fixture_root.dataroot, root)
    (root / fixture_root.version / "splits.json").write_text(
        json.dumps({"world_val": [fixture_root.scene_name]})
    )
    data = NuScenesTrainData(NuScenesSource(root, fixture_root.version, CONFIG, split="world_val"))
    res = evaluate_nds(data.source.nusc, _as_detections(data), eval_set="world_val")
    assert res.eval_set == "world_val" and res.num_ground_truth == 30
    assert res.nds == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(NdsInputError, match=r"unknown split 'world_x'.*world_val"):
        evaluate_nds(data.source.nusc, _as_detections(data), eval_set="world_x")
