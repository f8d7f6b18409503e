"""NDS through nuscenes-devkit's DetectionEval on a generated one-scene dataroot.

The fixture has one object of each of the ten detection classes in every sample, so a perfect
prediction has AP 1 for every class (mAP 1), zero TP errors and NDS 1. Shifting every box by
1.5 m keeps matches at the 2 m and 4 m thresholds only: AP 0.5 per class, mATE 1.5 (TP score 0),
the other TP errors 0, so NDS = (5 * 0.5 + 0 + 4 * 1) / 10 = 0.65.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from nuscenes_fixture import OBJECTS, make_nuscenes_dataroot, quat_matrix

from common.datasets.nds import (
    NdsInputError,
    NuScenesDevkitMissing,
    RigidTransform,
    bevformer_attribute,
    to_global_boxes,
)
from common.perception.detections import CLASS_NAMES, Detections


def test_bevformer_attribute_rule():
    assert bevformer_attribute("car", 3.0) == "vehicle.moving"
    assert bevformer_attribute("car", 0.1) == "vehicle.parked"
    assert bevformer_attribute("bus", 0.0) == "vehicle.stopped"
    assert bevformer_attribute("bus", 1.0) == "vehicle.moving"
    assert bevformer_attribute("pedestrian", 0.2) == "pedestrian.standing"
    assert bevformer_attribute("pedestrian", 0.3) == "pedestrian.moving"
    assert bevformer_attribute("bicycle", 2.0) == "cycle.with_rider"
    assert bevformer_attribute("motorcycle", 0.0) == "cycle.without_rider"
    assert bevformer_attribute("traffic_cone", 5.0) == ""
    with pytest.raises(NdsInputError, match="unknown detection class"):
        bevformer_attribute("tram", 0.0)


def test_to_global_boxes_geometry():
    """A box 10 m ahead of an ego at (100, 50) facing +y ends up at (100, 60), heading +y."""
    yaw = math.pi / 2
    ego = RigidTransform(
        rotation=np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]),
        translation=np.array([100.0, 50.0, 0.0]),
    )
    dets = Detections(
        centers=np.array([[10.0, 0.0, 1.0]]),
        sizes=np.array([[2.0, 4.5, 1.6]]),
        yaw=np.array([0.0]),
        velocity=np.array([[5.0, 0.0]]),
        scores=np.array([0.8]),
        labels=np.array([0]),
    )
    (rec,) = to_global_boxes("tok", dets, ego)
    np.testing.assert_allclose(rec["translation"], [100.0, 60.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(rec["velocity"], [0.0, 5.0], atol=1e-12)
    r = quat_matrix(np.array(rec["rotation"]))
    np.testing.assert_allclose(r[:, 0], [0.0, 1.0, 0.0], atol=1e-12)  # length axis along +y
    assert rec["size"] == [2.0, 4.5, 1.6]
    assert rec["detection_name"] == "car" and rec["attribute_name"] == "vehicle.moving"


def _ego_frame_predictions(info, shift_ego_x: float = 0.0) -> dict[str, Detections]:
    """The fixture's ground truth in each sample's ego frame (LIDAR_TOP key frame's ego pose)."""
    out = {}
    for i, token in enumerate(info.sample_tokens):
        pose = info.lidar_poses[i]
        r = quat_matrix(np.array(pose.rotation))
        t = np.array(pose.translation)
        ego_yaw = 2 * math.atan2(pose.rotation[3], pose.rotation[0])
        centers, sizes, yaws, vels = [], [], [], []
        for (center, size, q, vel), obj in zip(info.boxes[i], OBJECTS, strict=True):
            centers.append(r.T @ (center - t) + np.array([shift_ego_x, 0.0, 0.0]))
            sizes.append(size)
            yaws.append(obj.yaw - ego_yaw)
            vels.append((r.T @ np.array([vel[0], vel[1], 0.0]))[:2])
            assert np.allclose(q, [math.cos(obj.yaw / 2), 0, 0, math.sin(obj.yaw / 2)])
        n = len(OBJECTS)
        out[token] = Detections(
            centers=np.array(centers),
            sizes=np.array(sizes, dtype=np.float64),
            yaw=np.array(yaws),
            velocity=np.array(vels),
            scores=np.linspace(0.9, 0.5, n),
            labels=np.array([CLASS_NAMES.index(o.detection_name) for o in OBJECTS]),
        )
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed (extra 'nuscenes')")
    from common.datasets.nds import load_nuscenes

    info = make_nuscenes_dataroot(tmp_path_factory.mktemp("nuscenes"), num_samples=3)
    return info, load_nuscenes(info.dataroot, info.version)


def test_perfect_predictions_score_one(dataset, tmp_path):
    from common.datasets.nds import evaluate_nds

    info, nusc = dataset
    res = evaluate_nds(nusc, _ego_frame_predictions(info), work_dir=tmp_path)
    assert res.num_samples == 3
    assert res.num_ground_truth == 30 and res.num_predictions == 30
    for name in CLASS_NAMES:
        assert res.class_ap[name] == pytest.approx(1.0, abs=1e-9), name
    assert res.mean_ap == pytest.approx(1.0, abs=1e-9)
    for metric in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        assert res.tp_errors[metric] == pytest.approx(0.0, abs=1e-6), metric
    assert res.nds == pytest.approx(1.0, abs=1e-6)
    # the devkit leaves out velocity/attribute of cones and barriers, orientation of cones
    assert math.isnan(res.class_tp_errors["traffic_cone"]["orient_err"])
    assert math.isnan(res.class_tp_errors["barrier"]["vel_err"])
    assert not math.isnan(res.class_tp_errors["barrier"]["orient_err"])
    # the results JSON is the devkit's format and was kept in work_dir
    data = json.loads((tmp_path / "results_nusc.json").read_text())
    assert set(data) == {"meta", "results"} and data["meta"]["use_camera"] is True
    assert set(data["results"]) == set(info.sample_tokens)
    box = data["results"][info.sample_tokens[0]][0]
    assert box["detection_name"] == "car" and box["attribute_name"] == "vehicle.moving"
    np.testing.assert_allclose(box["translation"], info.boxes[0][0][0], atol=1e-9)
    summary = json.loads((tmp_path / "metrics_summary.json").read_text())
    assert summary["nd_score"] == pytest.approx(res.nds)
    json.dumps(res.as_dict())  # JSON-safe


def test_shifted_boxes_score_lower_by_the_expected_amount(dataset):
    from common.datasets.nds import evaluate_nds

    info, nusc = dataset
    res = evaluate_nds(nusc, _ego_frame_predictions(info, shift_ego_x=1.5))
    for name in CLASS_NAMES:
        by_th = res.class_ap_by_threshold[name]
        assert by_th[0.5] == pytest.approx(0.0) and by_th[1.0] == pytest.approx(0.0), name
        assert by_th[2.0] == pytest.approx(1.0) and by_th[4.0] == pytest.approx(1.0), name
    assert res.mean_ap == pytest.approx(0.5, abs=1e-9)
    assert res.tp_errors["trans_err"] == pytest.approx(1.5, abs=1e-6)
    assert res.tp_scores["trans_err"] == 0.0
    for metric in ("scale_err", "orient_err", "vel_err", "attr_err"):
        assert res.tp_errors[metric] == pytest.approx(0.0, abs=1e-6), metric
    assert res.nds == pytest.approx(0.65, abs=1e-6)
    assert res.results_path is None


def test_lidar_frame_input_gives_the_same_scores(dataset):
    """Boxes given in the LiDAR frame go through the LIDAR_TOP calibration first."""
    from common.datasets.nds import evaluate_nds

    info, nusc = dataset
    ego = _ego_frame_predictions(info)
    r = quat_matrix(np.array(info.lidar_calib.rotation))
    t = np.array(info.lidar_calib.translation)
    lidar_yaw = 2 * math.atan2(info.lidar_calib.rotation[3], info.lidar_calib.rotation[0])
    lidar = {}
    for token, d in ego.items():
        vel3 = np.concatenate([d.velocity, np.zeros((len(d), 1))], axis=1)
        lidar[token] = Detections(
            centers=(d.centers - t) @ r,  # r.T @ (p - t) row-wise
            sizes=d.sizes,
            yaw=d.yaw - lidar_yaw,
            velocity=(vel3 @ r)[:, :2],
            scores=d.scores,
            labels=d.labels,
        )
    res = evaluate_nds(nusc, lidar, frame="lidar")
    assert res.nds == pytest.approx(1.0, abs=1e-6)
    wrong = evaluate_nds(nusc, lidar, frame="ego")  # LiDAR boxes read as ego boxes: far off
    assert wrong.nds < 0.5


def test_subset_and_named_split(dataset):
    """Two of three samples score on their own; the devkit's mini_val split needs all three."""
    from common.datasets.nds import evaluate_nds

    info, nusc = dataset
    preds = _ego_frame_predictions(info)
    first_two = {t: preds[t] for t in info.sample_tokens[:2]}
    res = evaluate_nds(nusc, first_two)
    assert res.num_samples == 2 and res.num_ground_truth == 20
    assert res.nds == pytest.approx(1.0, abs=1e-6)

    full = evaluate_nds(nusc, preds, eval_set="mini_val")  # scene-0103 is in mini_val
    assert full.eval_set == "mini_val" and full.nds == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(NdsInputError, match="1 have no detections"):
        evaluate_nds(nusc, first_two, eval_set="mini_val")

    # an empty sample: its ten objects become misses, so every class loses recall
    missing_one = dict(first_two)
    missing_one[info.sample_tokens[2]] = Detections.empty()
    partial = evaluate_nds(nusc, missing_one)
    assert partial.num_ground_truth == 30 and partial.num_predictions == 20
    assert 0.3 < partial.mean_ap < 1.0
    assert partial.nds < full.nds


def test_bad_input_is_named(dataset):
    from common.datasets.nds import evaluate_nds

    info, nusc = dataset
    preds = _ego_frame_predictions(info)
    with pytest.raises(NdsInputError, match="not in the dataset"):
        evaluate_nds(nusc, {"no-such-sample": Detections.empty()})
    with pytest.raises(NdsInputError, match="no samples"):
        evaluate_nds(nusc, {})
    with pytest.raises(NdsInputError, match="unknown nuScenes eval config"):
        evaluate_nds(nusc, preds, config="detection_no_such_config")
    with pytest.raises(NdsInputError, match="unknown split"):
        evaluate_nds(nusc, preds, eval_set="nope")
    bad = preds[info.sample_tokens[0]]
    nan_centers = bad.centers.copy()
    nan_centers[0, 0] = np.nan
    broken = Detections(
        centers=nan_centers,
        sizes=bad.sizes,
        yaw=bad.yaw,
        velocity=bad.velocity,
        scores=bad.scores,
        labels=bad.labels,
    )
    with pytest.raises(NdsInputError, match="centers contains a non-finite"):
        evaluate_nds(nusc, {info.sample_tokens[0]: broken})
    bad_label = Detections(
        centers=bad.centers,
        sizes=bad.sizes,
        yaw=bad.yaw,
        velocity=bad.velocity,
        scores=bad.scores,
        labels=np.full(len(bad), -1),
    )
    with pytest.raises(NdsInputError, match="labels must be class indices"):
        evaluate_nds(nusc, {info.sample_tokens[0]: bad_label})


def test_missing_devkit_error_names_the_install_script():
    err = NuScenesDevkitMissing("NDS")
    assert isinstance(err, ImportError)
    assert "scripts/install-nuscenes.sh" in str(err)
