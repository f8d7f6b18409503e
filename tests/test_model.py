"""BEVFormer split API: split equivalence, precisions, batching, temporal state, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.perception.detections import CLASS_NAMES, Detections
from common.perception.model import (
    BEVHistory,
    FrameMeta,
    ModelInputError,
    ModelInputs,
    SplitFeatures,
    build_model,
)
from common.perception.model.bevformer import BEVFormer
from common.perception.model.configs import CONFIGS


@pytest.fixture(scope="module")
def test_model():
    return build_model("test")


@pytest.fixture(scope="module")
def nano_model():
    return build_model("nano")


def assert_same_detections(a: Detections, b: Detections, atol: float = 1e-5) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_allclose(a.scores, b.scores, rtol=0, atol=atol)
    np.testing.assert_allclose(a.centers, b.centers, rtol=0, atol=1e-4)
    np.testing.assert_allclose(a.sizes, b.sizes, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=0, atol=1e-5)


def check_sensible(dets: Detections, model: BEVFormer, meta: FrameMeta) -> None:
    cfg = model.config
    assert 0 < len(dets) <= cfg.max_num
    for arr in (dets.centers, dets.sizes, dets.yaw, dets.velocity, dets.scores):
        assert np.all(np.isfinite(arr))
    assert np.all(dets.sizes > 0)
    assert np.all((dets.scores >= 0) & (dets.scores <= 1))
    assert np.all(np.diff(dets.scores) <= 0), "top-k scores come sorted"
    assert np.all((dets.labels >= 0) & (dets.labels < len(CLASS_NAMES)))
    assert np.all(np.abs(dets.yaw) <= math.pi + 1e-9)
    # back in the LiDAR frame every centre lies inside the point-cloud range
    inv = np.linalg.inv(meta.lidar2ego)
    lidar = dets.centers @ inv[:3, :3].T + inv[:3, 3]
    lo, hi = np.array(cfg.pc_range[:3]), np.array(cfg.pc_range[3:])
    assert np.all(lidar >= lo - 1e-4) and np.all(lidar <= hi + 1e-4)
    assert set(dets.to_records()[0]) == {
        "x", "y", "z", "w", "l", "h", "yaw", "vx", "vy", "score", "label"
    }  # fmt: skip


def test_block_counts():
    assert build_model("test").num_blocks == 16
    for name, n in (("nano", 16), ("tiny", 16), ("small", 33), ("base", 33)):
        assert CONFIGS[name].num_blocks == n


def test_split_equivalence_every_block_test(test_model):
    x = test_model.example_inputs(seed=3)
    ref = test_model(x)
    check_sensible(ref, test_model, x.meta)
    for k in range(1, test_model.num_blocks + 1):
        feats = test_model.run_local(x, split=k, precision="fp32")
        assert next(iter(feats.tensors)) == "x" and feats.split == k
        assert_same_detections(test_model.run_cloud(feats, x.meta, split=k), ref)
    # and the cloud really uses the features it is given
    feats.tensors["x"] = feats.tensors["x"] + 1.0
    changed = test_model.run_cloud(feats, x.meta, split=test_model.num_blocks)
    assert not np.allclose(changed.scores, ref.scores, rtol=0, atol=1e-6)


def test_split_equivalence_at_every_layout_change_nano(nano_model):
    # The test model (same ResNet-50 layout) checks every block; nano checks the first and last
    # block and both sides of every stage boundary, where the tensors that travel change.
    x = nano_model.example_inputs(seed=0)
    ref = nano_model(x)
    check_sensible(ref, nano_model, x.meta)
    for k in (1, 3, 4, 7, 8, 13, 14, nano_model.num_blocks):
        feats = nano_model.run_local(x, split=k)
        assert_same_detections(nano_model.run_cloud(feats, x.meta, split=k), ref)


def test_split_layout_sends_needed_stage_outputs(test_model):
    # test mirrors base: C3 (after block 7) and C4 (after block 13) go to the neck
    assert list(test_model.split_layout(7)) == ["x"]
    assert list(test_model.split_layout(8)) == ["x", "c3"]
    assert list(test_model.split_layout(13)) == ["x", "c3"]
    assert list(test_model.split_layout(14)) == ["x", "c3", "c4"]
    with torch.device("meta"):
        base = BEVFormer(CONFIGS["base"])
        tiny = BEVFormer(CONFIGS["tiny"])
    assert base.split_layout(1) == {"x": (256, 232, 400)}
    assert list(base.split_layout(31)) == ["x", "c3", "c4"]
    assert base.split_layout(33)["x"] == (2048, 29, 50)
    assert list(tiny.split_layout(16)) == ["x"]  # tiny's neck takes C5 only
    feats = test_model.run_local(test_model.example_inputs(), 14)
    for name, shape in test_model.split_layout(14).items():
        assert tuple(feats.tensors[name].shape) == (6, *shape)


def test_batched_matches_unbatched(test_model):
    xb = test_model.example_inputs(seed=5, batch=2)
    assert tuple(xb.images.shape) == (2, 6, 3, *test_model.config.image_size)
    outs = test_model(xb)
    assert isinstance(outs, list) and len(outs) == 2
    single = test_model(test_model.example_inputs(seed=5))
    assert_same_detections(outs[0], single, atol=1e-5)
    feats = test_model.run_local(xb, split=9)
    assert feats.tensors["x"].shape[:2] == (2, 6)
    split_outs = test_model.run_cloud(feats, xb.meta, split=9)
    for a, b in zip(split_outs, outs, strict=True):
        assert_same_detections(a, b)


def test_precisions_dtypes_and_cloud_accepts_any_float(test_model):
    x = test_model.example_inputs(seed=1)
    ref = test_model(x)
    f32 = test_model.run_local(x, 10, "fp32")
    f16 = test_model.run_local(x, 10, "fp16")
    f8 = test_model.run_local(x, 10, "fp8")
    assert all(t.dtype == torch.float32 for t in f32.tensors.values())
    assert all(t.dtype == torch.float16 for t in f16.tensors.values())
    assert all(t.dtype == torch.float8_e4m3fn for t in f8.tensors.values())
    assert f16.scales == {"x": 1.0, "c3": 1.0}
    assert all(s > 0 for s in f8.scales.values()) and f8.scales["x"] != 1.0
    for name, t32 in f32.tensors.items():
        real8 = f8.tensors[name].float() * f8.scales[name]
        err = (real8 - t32).abs().max() / t32.abs().max()
        assert err < 0.1, f"fp8 {name} relative error {err}"
        assert (f16.tensors[name].float() - t32).abs().max() / t32.abs().max() < 0.01
    for feats in (f16, f8):
        dets = test_model.run_cloud(feats, x.meta, 10)
        check_sensible(dets, test_model, x.meta)
        assert abs(dets.scores[0] - ref.scores[0]) < 1e-2
    # what the codec hands back: float32 tensors with the original scales; and bfloat16
    decoded = SplitFeatures(
        10, "fp8", {n: t.float() for n, t in f8.tensors.items()}, dict(f8.scales)
    )
    assert_same_detections(
        test_model.run_cloud(decoded, x.meta, 10), test_model.run_cloud(f8, x.meta, 10)
    )
    bf = SplitFeatures(10, "fp32", {n: t.bfloat16() for n, t in f32.tensors.items()}, {})
    assert len(test_model.run_cloud(bf, x.meta, 10)) == len(ref)


def test_inference_mode_outputs(test_model):
    feats = test_model.run_local(test_model.example_inputs(), 3)
    assert feats.tensors["x"].is_inference()
    assert not feats.tensors["x"].requires_grad


def test_history_uses_previous_bev_and_resets(test_model):
    x = test_model.example_inputs(seed=2)
    base = x.meta.to_wire()

    def frame(t: float, scene: str = "s1", dx: float = 0.0) -> FrameMeta:
        w = dict(base, timestamp=t, scene_token=scene)
        cb = list(w["can_bus"])
        cb[0] += dx
        w["can_bus"] = cb
        return FrameMeta.from_wire(w)

    feats = test_model.run_local(x, 5)
    plain = test_model.run_cloud(feats, frame(0.0), 5)
    hist = BEVHistory(max_gap_s=1.0)
    first = test_model.run_cloud(feats, frame(0.0), 5, history=hist)
    assert_same_detections(first, plain)  # no previous BEV yet: identical to history=None
    assert hist.prev_bev is not None and hist.prev_bev.shape == (64, 32)
    second = test_model.run_cloud(feats, frame(0.5, dx=2.0), 5, history=hist)
    assert not np.allclose(second.scores, plain.scores, atol=1e-7), "the prior BEV changes output"
    assert hist.resets == 0
    test_model.run_cloud(feats, frame(0.9, scene="s2"), 5, history=hist)  # new scene: reset
    assert hist.resets == 1
    test_model.run_cloud(feats, frame(5.0, scene="s2"), 5, history=hist)  # gap 4.1 s > 1 s
    assert hist.resets == 2
    again = test_model.run_cloud(feats, frame(5.5, scene="s2", dx=2.0), 5, history=hist)
    assert_same_detections(again, second)  # same prior, same motion: same output
    # a batch mixing a sample with a previous BEV and one without
    xb = test_model.example_inputs(seed=2, batch=2)
    fb = test_model.run_local(xb, 5)
    h1 = BEVHistory(max_gap_s=1.0)
    test_model.run_cloud(feats, frame(0.0), 5, history=h1)
    metas = [frame(0.5, dx=2.0), xb.meta[1]]
    mixed = test_model.run_cloud(fb, metas, 5, history=[h1, None])
    assert_same_detections(mixed[0], second)
    assert_same_detections(mixed[1], test_model.run_cloud(fb, metas, 5)[1])


def test_bad_inputs_fail_clearly(test_model):
    x = test_model.example_inputs()
    h, w = test_model.config.image_size
    with pytest.raises(ModelInputError, match="cameras"):
        test_model(ModelInputs(torch.zeros(5, 3, h, w), x.meta))
    with pytest.raises(ModelInputError, match="float32"):
        test_model(ModelInputs(x.images.double(), x.meta))
    with pytest.raises(ModelInputError, match="expects"):
        test_model(ModelInputs(torch.zeros(6, 3, h + 32, w), x.meta))
    with pytest.raises(ModelInputError, match="channels"):
        test_model(ModelInputs(torch.zeros(6, 4, h, w), x.meta))
    with pytest.raises(ModelInputError, match="list"):
        test_model(ModelInputs(x.images[None], x.meta))
    with pytest.raises(ModelInputError, match="FrameMeta"):
        test_model(ModelInputs(x.images, {"lidar2img": 1}))
    for k in (0, 17, True, 2.0, "3"):
        with pytest.raises(ModelInputError, match="split"):
            test_model.run_local(x, k)
    with pytest.raises(ModelInputError, match="precision"):
        test_model.run_local(x, 1, "int8")
    feats = test_model.run_local(x, 9)
    with pytest.raises(ModelInputError, match="block 9"):
        test_model.run_cloud(feats, x.meta, 8)
    with pytest.raises(ModelInputError, match="needs tensors"):
        test_model.run_cloud(SplitFeatures(9, "fp32", {"x": feats.tensors["x"]}), x.meta, 9)
    bad = dict(feats.tensors, x=feats.tensors["x"][:, :, :-1])
    with pytest.raises(ModelInputError, match="shape"):
        test_model.run_cloud(SplitFeatures(9, "fp32", bad), x.meta, 9)
    ints = {n: t.to(torch.int32) for n, t in feats.tensors.items()}
    with pytest.raises(ModelInputError, match="float"):
        test_model.run_cloud(SplitFeatures(9, "fp32", ints), x.meta, 9)
    with pytest.raises(ModelInputError, match="scale"):
        test_model.run_cloud(SplitFeatures(9, "fp8", feats.tensors, {"x": -1.0}), x.meta, 9)
    nan = dict(feats.tensors)
    nan["c3"] = nan["c3"].clone()
    nan["c3"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ModelInputError, match="non-finite"):
        test_model.run_cloud(SplitFeatures(9, "fp32", nan), x.meta, 9)
    with pytest.raises(ModelInputError, match="history"):
        test_model.run_cloud(feats, x.meta, 9, history=object())
    meta5 = FrameMeta.from_wire(dict(x.meta.to_wire(), lidar2img=x.meta.lidar2img[:5].tolist()))
    with pytest.raises(ModelInputError, match="cameras"):
        test_model.run_cloud(feats, meta5, 9)
    with pytest.raises(ValueError, match="unknown model"):
        build_model("huge")


def test_build_is_deterministic():
    a, b = build_model("test"), build_model("test")
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    assert not a.training


def test_micro_and_test_are_nano_made_smaller():
    nano, micro, test = CONFIGS["nano"], CONFIGS["micro"], CONFIGS["test"]
    shared = ("depth", "stage_blocks", "style", "stage_with_dcn", "out_indices", "num_outs",
              "img_norm", "temporal_shift", "num_heads", "num_classes", "pc_range")  # fmt: skip
    for cfg in (micro, test):
        assert all(getattr(cfg, k) == getattr(nano, k) for k in shared), cfg.name
    # the sizes as the module docstring gives them (micro: half nano's image, a 25x25 BEV, ...)
    assert (micro.name, micro.base_width, micro.embed_dims, micro.image_size) == (
        "micro",
        16,
        128,
        (128, 224),
    )
    assert (micro.bev_h, micro.encoder_layers, micro.decoder_layers, micro.num_query) == (
        25,
        2,
        3,
        150,
    )
    assert (test.name, test.base_width, test.embed_dims, test.bev_h, test.num_query) == (
        "test",
        8,
        32,
        8,
        40,
    )
    assert micro.rotate_center == (12.5, 12.5) and test.rotate_center == (4.0, 4.0)
