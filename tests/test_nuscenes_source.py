"""The nuScenes frame source: pure parts always, the devkit driver on a generated dataroot."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from nuscenes_fixture import (
    CAMERA_RGB,
    CAMERAS,
    EGO_YAW_RATE,
    can_pose_message,
    make_nuscenes_dataroot,
    rigid,
)

from common.datasets.nuscenes import (
    EgoMotion,
    NuScenesSourceError,
    can_bus_from_messages,
    can_bus_vector,
    lidar2img_matrix,
    motion_from_poses,
    prepare_images,
)
from common.perception.model import FrameMeta, get_config
from common.perception.model.configs import CAFFE_NORM, TORCHVISION_NORM

# the "test" model with a 96x54 camera image padded to 96x64: the fixture's 32x18 JPEGs scale by 3
CONFIG = get_config("test").replace(original_size=(54, 96))


def _yaw_q(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


# --- pure parts (no devkit) -------------------------------------------------------------------


def test_can_bus_layout_and_patch_angle():
    motion = EgoMotion(accel=(1, 2, 3), rotation_rate=(4, 5, 6), velocity=(7, 8, 9))
    cb = can_bus_vector([10.0, 20.0, 0.5], _yaw_q(-math.pi / 2), motion)
    assert cb.shape == (18,)
    np.testing.assert_allclose(cb[0:3], [10.0, 20.0, 0.5])
    np.testing.assert_allclose(cb[3:7], _yaw_q(-math.pi / 2))
    np.testing.assert_allclose(cb[7:16], np.arange(1, 10))
    assert cb[17] == pytest.approx(270.0)  # negative yaw wraps into 0..360
    assert cb[16] == pytest.approx(math.radians(270.0))


def test_can_bus_message_choice_follows_bevformer():
    msgs = [
        {"utime": t, "accel": [t, 0, 0], "rotation_rate": [0, t, 0], "vel": [0, 0, t]}
        for t in (100, 200, 300)
    ]
    assert can_bus_from_messages(msgs, 150).accel == (200.0, 0.0, 0.0)  # first one later
    assert can_bus_from_messages(msgs, 200).velocity == (0.0, 0.0, 300.0)  # strictly later
    assert can_bus_from_messages(msgs, 50).rotation_rate == (0.0, 100.0, 0.0)
    assert can_bus_from_messages(msgs, 999).accel == (300.0, 0.0, 0.0)  # none later: the last
    with pytest.raises(NuScenesSourceError, match="no CAN-bus"):
        can_bus_from_messages([], 0)
    with pytest.raises(NuScenesSourceError, match="message 1 has no integer 'utime'"):
        can_bus_from_messages([msgs[0], {"accel": [0, 0, 0]}], 150)
    with pytest.raises(NuScenesSourceError, match="'vel'"):
        can_bus_from_messages([{"utime": 1, "accel": [0, 0, 0], "rotation_rate": [0, 0, 0]}], 0)


def test_motion_from_poses():
    # ego at the origin facing +y, 2 m/s along its heading, turning at 0.2 rad/s
    cur = ([0.0, 0.0, 0.0], _yaw_q(math.pi / 2))
    before = ([0.0, -1.0, 0.0], _yaw_q(math.pi / 2 - 0.1), 0.5)
    after = ([0.0, 1.0, 0.0], _yaw_q(math.pi / 2 + 0.1), 0.5)
    m = motion_from_poses(cur, before, after)
    np.testing.assert_allclose(m.velocity, [2.0, 0.0, 0.0], atol=1e-12)  # ego frame: forward
    assert m.rotation_rate == pytest.approx((0.0, 0.0, 0.2))
    assert m.accel == (0.0, 0.0, 0.0)
    one_sided = motion_from_poses(cur, None, after)
    np.testing.assert_allclose(one_sided.velocity, [2.0, 0.0, 0.0], atol=1e-12)
    assert motion_from_poses(cur, None, None) == EgoMotion()


def test_lidar2img_matrix_projects_and_scales():
    k = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    # camera looking along ego +x from (1, 0, 1.5); LiDAR at the ego origin, no rotation
    cam2ego = rigid([1.0, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])
    eye = np.eye(4)
    m = lidar2img_matrix(k, cam2ego, eye, eye, eye, scale=(0.5, 0.25))
    p = m @ np.array([11.0, -1.0, 1.5, 1.0])  # 10 m ahead, 1 m to the right
    u, v, d = p[0] / p[2], p[1] / p[2], p[2]
    assert d == pytest.approx(10.0)
    assert u == pytest.approx((50 + 100 * 1.0 / 10) * 0.5)
    assert v == pytest.approx(40 * 0.25)
    with pytest.raises(NuScenesSourceError, match="3x3"):
        lidar2img_matrix(np.eye(4), cam2ego, eye, eye, eye)


def test_prepare_images_normalises_pads_and_orders_channels():
    rgb = [np.full((18, 32, 3), (10 * i, 100, 200), np.uint8) for i in range(6)]
    images, scales = prepare_images(rgb, CONFIG)
    assert images.dtype == torch.float32 and tuple(images.shape) == (6, 3, 64, 96)
    assert scales == [(3.0, 3.0)] * 6
    mean = CAFFE_NORM[0]  # caffe style: BGR minus mean, std 1
    for i in range(6):
        assert float(images[i, 0, :54].mean()) == pytest.approx(200 - mean[0], abs=1e-4)
        assert float(images[i, 2, :54].mean()) == pytest.approx(10 * i - mean[2], abs=1e-4)
    assert float(images[:, :, 54:].abs().max()) == 0.0  # zero padding below the image
    rgb_cfg = CONFIG.replace(img_norm=TORCHVISION_NORM)
    images, _ = prepare_images(rgb, rgb_cfg)
    (m_r, _, _), (s_r, _, _) = TORCHVISION_NORM[0], TORCHVISION_NORM[1]
    assert float(images[3, 0, :54].mean()) == pytest.approx((30 - m_r) / s_r, abs=1e-5)
    same_size = [np.full((54, 96, 3), (10 * i, 100, 200), np.uint8) for i in range(6)]
    unscaled, scales = prepare_images(same_size, CONFIG)  # no resize: uint8 straight in
    assert scales == [(1.0, 1.0)] * 6
    torch.testing.assert_close(unscaled, prepare_images(rgb, CONFIG)[0], atol=1e-4, rtol=0)
    with pytest.raises(NuScenesSourceError, match="expected 6 camera images"):
        prepare_images(rgb[:5], CONFIG)


def test_bilinear_resize_matches_half_pixel_downsampling():
    """Halving averages 2x2 blocks (OpenCV INTER_LINEAR at scale 0.5), as BEVFormer-tiny's 0.5."""
    a = np.arange(4 * 6 * 3, dtype=np.float32).reshape(4, 6, 3)
    from common.datasets.nuscenes import resize_bilinear

    out = resize_bilinear(a, (2, 3))
    expected = a.reshape(2, 2, 3, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(out, expected, atol=1e-5)


# --- the devkit driver ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed (extra 'nuscenes')")
    from common.datasets.nds import load_nuscenes

    plain = make_nuscenes_dataroot(tmp_path_factory.mktemp("plain"), num_samples=3)
    can = make_nuscenes_dataroot(tmp_path_factory.mktemp("can"), num_samples=3, with_can_bus=True)
    return {
        "plain": (plain, load_nuscenes(plain.dataroot, plain.version)),
        "can": (can, load_nuscenes(can.dataroot, can.version)),
    }


def _source(datasets, which="plain", **kw):
    from common.datasets.nuscenes import NuScenesSource

    info, nusc = datasets[which]
    return info, NuScenesSource(
        info.dataroot, info.version, kw.pop("config", CONFIG), nusc=nusc, **kw
    )


def test_frames_in_scene_order_with_the_model_shapes(datasets):
    info, src = _source(datasets)
    frames = list(src)
    assert len(src) == len(frames) == 3
    assert [f.sample_token for f in frames] == info.sample_tokens
    assert [f.index_in_scene for f in frames] == [0, 1, 2]
    for f, ts in zip(frames, info.sample_timestamps_us, strict=True):
        meta = f.meta
        assert isinstance(meta, FrameMeta)
        assert f.scene_name == info.scene_name and meta.scene_token == info.scene_token
        assert f.timestamp_us == ts and meta.timestamp == pytest.approx(ts * 1e-6)
        assert tuple(f.inputs.images.shape) == (6, 3, 64, 96)
        assert meta.lidar2img.shape == (6, 4, 4)
        assert meta.img_shape == (64, 96) and meta.ori_shape == (54, 96)
        assert [p.split("/")[-2] for p in f.image_paths] == list(CAMERAS)
    # each camera's flat colour lands in its slot, as BGR minus the caffe mean
    images = frames[0].inputs.images
    for i, cam in enumerate(CAMERAS):
        r, g, b = CAMERA_RGB[cam]
        got = images[i, :, :54].mean(dim=(1, 2)).numpy()
        np.testing.assert_allclose(got, np.array([b, g, r]) - np.array(CAFFE_NORM[0]), atol=2.5)
    assert float(images[:, :, 54:].abs().max()) == 0.0
    # poses are the LiDAR key frame's
    np.testing.assert_allclose(
        frames[1].meta.ego2global_translation, info.lidar_poses[1].translation
    )
    np.testing.assert_allclose(frames[1].meta.lidar2ego, info.lidar_calib.matrix())
    # the wire form survives a round trip
    back = FrameMeta.from_wire(frames[2].meta.to_wire())
    np.testing.assert_array_equal(back.lidar2img, frames[2].meta.lidar2img)


def test_lidar2img_projects_a_known_point_with_ego_motion_compensation(datasets):
    """A point 10 m along each camera's optical axis (at the camera's own timestamp) lands on the
    image centre of the resized image, at depth 10."""
    info, src = _source(datasets)
    i = 1
    meta = src.frame(info.sample_tokens[i]).meta
    lidar2global = info.lidar_poses[i].matrix() @ info.lidar_calib.matrix()
    cx, cy = info.intrinsic[0, 2] * 3, info.intrinsic[1, 2] * 3
    for c, cam in enumerate(CAMERAS):
        cam2global = info.camera_poses[i][cam].matrix() @ info.camera_calibs[cam].matrix()
        p_global = cam2global @ np.array([0.0, 0.0, 10.0, 1.0])
        p_lidar = np.linalg.inv(lidar2global) @ p_global
        q = meta.lidar2img[c] @ p_lidar
        assert q[2] == pytest.approx(10.0, abs=1e-6), cam
        assert q[0] / q[2] == pytest.approx(cx, abs=1e-6) and q[1] / q[2] == pytest.approx(
            cy, abs=1e-6
        )
        # an off-axis point: 2 m right, 1 m down in the camera, 8 m deep
        p_lidar = np.linalg.inv(lidar2global) @ cam2global @ np.array([2.0, 1.0, 8.0, 1.0])
        q = meta.lidar2img[c] @ p_lidar
        assert q[0] / q[2] == pytest.approx(cx + 3 * 20.0 * 2.0 / 8.0, abs=1e-6)
        assert q[1] / q[2] == pytest.approx(cy + 3 * 20.0 * 1.0 / 8.0, abs=1e-6)
    # ignoring the camera's own ego pose would be off by pixels for CAM_BACK_RIGHT (38 ms late)
    cam = "CAM_BACK_RIGHT"
    c = CAMERAS.index(cam)
    cam2global = info.camera_poses[i][cam].matrix() @ info.camera_calibs[cam].matrix()
    naive_cam2global = info.lidar_poses[i].matrix() @ info.camera_calibs[cam].matrix()
    p_lidar = np.linalg.inv(lidar2global) @ cam2global @ np.array([0.0, 0.0, 10.0, 1.0])
    p_naive = np.linalg.inv(naive_cam2global) @ lidar2global @ p_lidar
    assert abs(20.0 * 3 * p_naive[0] / p_naive[2]) > 1.0


def test_lidar2img_equals_bevformers_sensor2lidar_construction(datasets):
    """BEVFormer's route: the converter's sensor2lidar rotation/translation (row-vector form,
    ``points @ R.T + T``), then the dataset's lidar2cam and ``viewpad @ lidar2cam_rt.T``."""
    info, src = _source(datasets, config=CONFIG.replace(original_size=(18, 32)))  # scale 1
    i = 2
    meta = src.frame(info.sample_tokens[i]).meta
    l2e = info.lidar_calib.matrix()
    e2g = info.lidar_poses[i].matrix()
    inv_l2e_r, inv_e2g_r = np.linalg.inv(l2e[:3, :3]), np.linalg.inv(e2g[:3, :3])
    for c, cam in enumerate(CAMERAS):
        s2e = info.camera_calibs[cam].matrix()
        s_e2g = info.camera_poses[i][cam].matrix()
        r = (s2e[:3, :3].T @ s_e2g[:3, :3].T) @ (inv_e2g_r.T @ inv_l2e_r.T)
        t = (s2e[:3, 3] @ s_e2g[:3, :3].T + s_e2g[:3, 3]) @ (inv_e2g_r.T @ inv_l2e_r.T)
        t -= e2g[:3, 3] @ (inv_e2g_r.T @ inv_l2e_r.T) + l2e[:3, 3] @ inv_l2e_r.T
        sensor2lidar_r, sensor2lidar_t = r.T, t
        lidar2cam_r = np.linalg.inv(sensor2lidar_r)
        lidar2cam_t = sensor2lidar_t @ lidar2cam_r.T
        rt = np.eye(4)
        rt[:3, :3] = lidar2cam_r.T
        rt[3, :3] = -lidar2cam_t
        viewpad = np.eye(4)
        viewpad[:3, :3] = info.intrinsic
        np.testing.assert_allclose(meta.lidar2img[c], viewpad @ rt.T, atol=1e-9, err_msg=cam)


def test_can_bus_from_the_expansion(datasets):
    info, src = _source(datasets, "can")
    for f, ts, pose in zip(src, info.sample_timestamps_us, info.lidar_poses, strict=True):
        assert f.can_bus_source == "can_bus"
        cb = f.meta.can_bus
        np.testing.assert_allclose(cb[0:3], pose.translation)
        np.testing.assert_allclose(cb[3:7], pose.rotation)
        start = info.sample_timestamps_us[0] - 100_000 + 7_000  # the fixture's 50 Hz messages
        first_later = start + ((ts - start) // 20_000 + 1) * 20_000
        msg = can_pose_message(first_later)
        np.testing.assert_allclose(cb[7:10], msg["accel"])
        np.testing.assert_allclose(cb[10:13], msg["rotation_rate"])
        np.testing.assert_allclose(cb[13:16], msg["vel"])
        yaw = math.degrees(2 * math.atan2(pose.rotation[3], pose.rotation[0])) % 360
        assert cb[17] == pytest.approx(yaw) and cb[16] == pytest.approx(math.radians(yaw))


def test_can_bus_fallbacks_without_the_expansion(datasets):
    _, src = _source(datasets, "plain")
    frames = list(src)
    assert {f.can_bus_source for f in frames} == {"ego_pose"}
    mid = frames[1].meta.can_bus
    # 10 m/s along the heading, turning at 0.1 rad/s: the central chord over 1 s is 9.996 m
    np.testing.assert_allclose(mid[13:16], [10.0, 0.0, 0.0], atol=0.01)
    assert mid[12] == pytest.approx(EGO_YAW_RATE, abs=1e-9)
    np.testing.assert_allclose(mid[7:10], 0.0)
    zeros = list(_source(datasets, "plain", can_bus_mode="zeros")[1])
    assert {f.can_bus_source for f in zeros} == {"zeros"}
    np.testing.assert_allclose(zeros[1].meta.can_bus[7:16], 0.0)
    np.testing.assert_allclose(zeros[1].meta.can_bus[0:7], mid[0:7])
    with pytest.raises(NuScenesSourceError, match="CAN-bus expansion is not in"):
        _source(datasets, "plain", can_bus_mode="can_bus")


def test_selection_and_bad_requests(datasets):
    info, src = _source(datasets, max_frames=2)
    assert src.sample_tokens == info.sample_tokens[:2]
    assert len(_source(datasets, split="mini_val")[1]) == 3
    assert len(_source(datasets, scenes=[info.scene_name])[1]) == 3
    with pytest.raises(NuScenesSourceError, match="no scene of split 'mini_train'"):
        _source(datasets, split="mini_train")
    with pytest.raises(NuScenesSourceError, match="unknown split"):
        _source(datasets, split="nope")
    with pytest.raises(NuScenesSourceError, match="scene 'scene-9999' is not"):
        _source(datasets, scenes=["scene-9999"])
    with pytest.raises(NuScenesSourceError, match="max_frames"):
        _source(datasets, max_frames=0)
    with pytest.raises(NuScenesSourceError, match="can_bus_mode"):
        _source(datasets, can_bus_mode="guess")
    with pytest.raises(NuScenesSourceError, match="not in this source"):
        src.frame("nope")


def test_version_is_detected(tmp_path):
    from common.datasets.nuscenes import detect_version

    with pytest.raises(NuScenesSourceError, match="no nuScenes tables"):
        detect_version(tmp_path)
    make_nuscenes_dataroot(tmp_path, num_samples=1)
    assert detect_version(tmp_path) == "v1.0-mini"
    (tmp_path / "v1.0-trainval").mkdir()
    (tmp_path / "v1.0-trainval" / "sample.json").write_text("[]")
    with pytest.raises(NuScenesSourceError, match="several nuScenes versions"):
        detect_version(tmp_path)
    with pytest.raises(NuScenesSourceError, match="not a directory"):
        detect_version(tmp_path / "nope")


def test_readme_example_on_the_fixture(tmp_path):
    """The README's usage, with the test model and no checkpoint, end to end."""
    pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed (extra 'nuscenes')")
    from common.datasets.nds import evaluate_nds
    from common.datasets.nuscenes import NuScenesSource
    from common.perception.model import BEVHistory, build_model

    make_nuscenes_dataroot(tmp_path, num_samples=2)
    model = build_model("test")
    src = NuScenesSource(tmp_path, config="test", split="mini_val", max_frames=2)
    history = BEVHistory()
    dets = {f.sample_token: model(f.inputs, history=history) for f in src}
    result = evaluate_nds(src.nusc, dets)
    assert result.num_samples == 2 and 0.0 <= result.nds <= 1.0  # random weights: any score


def test_missing_image_is_named(datasets, tmp_path):
    from common.datasets.nds import load_nuscenes
    from common.datasets.nuscenes import NuScenesSource

    info = make_nuscenes_dataroot(tmp_path, num_samples=2)
    victim = next((tmp_path / "samples" / "CAM_BACK_LEFT").iterdir())
    victim.unlink()
    src = NuScenesSource(tmp_path, info.version, CONFIG, nusc=load_nuscenes(tmp_path, info.version))
    with pytest.raises(NuScenesSourceError, match="CAM_BACK_LEFT image missing"):
        list(src)


def test_frames_run_through_the_test_model(datasets):
    from common.perception.model import build_model

    model = build_model("test")
    info, src = _source(datasets, config="test")  # the model's own 96x64 input, no padding
    frame = next(iter(src))
    assert tuple(frame.inputs.images.shape) == (6, 3, 64, 96)
    dets = model(frame.inputs)
    assert len(dets) > 0 and np.all(np.isfinite(dets.centers))
    # the temporal path: one scene, 0.5 s apart, so the previous BEV is kept across frames
    from common.perception.model import BEVHistory

    history = BEVHistory()
    for f in src:
        model(f.inputs, history=history)
    assert history.prev_bev is not None and history.resets == 0
    assert history.scene_token == info.scene_token
