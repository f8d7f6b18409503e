"""The onnx and torch-compiled engines against the torch reference (the test configuration).

ONNX files are exported once per machine into pytest's cache (``.pytest_cache/d/onnx``): the
first run exports them (a few seconds each), later runs reuse them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from common.codec.frame import FrameDecoder
from common.compute.compiled import CompiledParts, fold_batchnorm
from common.compute.parts import (
    CloudPart,
    PartsModel,
    TorchParts,
    cloud_example,
    dense_copy,
)
from common.perception.model import build_model
from common.perception.model.history import BEVHistory
from common.perception.pipeline import CloudPipeline, VehiclePipeline, allowed_shapes

ort = pytest.importorskip("onnxruntime")

from common.compute.onnx_engine import OnnxParts  # noqa: E402  (after the skip: needs onnxruntime)

#: Splits whose cloud graphs are exported in the tests: every layout of the test configuration
#: (x alone: 1..7, x + c3: 8..13, x + c3 + c4: 14..16) and each stage's last block (3, 7, 13, 16,
#: where x is itself a neck input).
CLOUD_SPLITS = (1, 3, 7, 8, 13, 14, 16)
FP32_TOL = 1e-4


@pytest.fixture(scope="module")
def model():
    return build_model("test")


@pytest.fixture(scope="module")
def onnx_parts(model, request):
    """The CPU default: the cloud's backbone graph in ONNX Runtime, the BEV head in torch."""
    return OnnxParts(model, cache_dir=request.config.cache.mkdir("onnx"))


@pytest.fixture(scope="module")
def onnx_whole(model, request):
    """The whole cloud graph (dense encoder) in ONNX Runtime, as the GPU providers run it."""
    return OnnxParts(model, cache_dir=request.config.cache.mkdir("onnx"), cloud_graph="whole")


@pytest.fixture(scope="module")
def compiled_parts(model):
    return CompiledParts(model, compile=False)


def frames(model, n: int, seed: int = 5):
    """n consecutive frames of one scene, 0.5 s apart."""
    base = model.example_inputs(seed=seed)
    return [
        replace(base, meta=replace(base.meta, timestamp=1000.0 + 0.5 * i, scene_token="scene"))
        for i in range(n)
    ]


def _max_diff(a, b) -> float:
    return float((a - b).abs().max())


def test_dense_cross_attention_equals_sparse(model):
    """The dense (masked) spatial cross-attention gives the sparse (gathered) one's outputs."""
    dense = dense_copy(model)
    for with_prev in (False, True):
        inputs = cloud_example(model, 5, with_prev=with_prev)
        with torch.inference_mode():
            ref = CloudPart(model, 5)(*inputs)
            got = CloudPart(dense, 5)(*inputs)
        for r, g in zip(ref, got, strict=True):
            assert _max_diff(r, g) <= 1e-5
        assert _max_diff(ref[2], got[2]) < float(ref[2].abs().max())  # not both empty


def test_has_prev_false_is_no_previous_bev(model):
    """A placeholder previous BEV with has_prev False gives exactly the no-history outputs."""
    inputs = list(cloud_example(model, 4, with_prev=True))
    part = CloudPart(model, 4)
    with torch.inference_mode():
        with_prev = part(*inputs)
        inputs[-1] = torch.tensor([False])
        ignored = part(*inputs)
        none = model.pts_bbox_head.forward_aligned(*_mlvl(model, 4, inputs), None, inputs[-2], None)
    assert _max_diff(with_prev[1], ignored[1]) > 1e-6  # the previous BEV mattered
    for a, b in zip(ignored, none, strict=True):
        assert torch.equal(a, b)


def _mlvl(model, split, inputs):
    """The neck's levels and the head's other inputs before prev (for forward_aligned)."""
    cfg = model.config
    n = len(model.split_layout(split))
    outs = {
        int(k[1:]) - 2: t
        for k, t in zip(model.split_layout(split), inputs[:n], strict=True)
        if k != "x"
    }
    x = inputs[0]
    s_k = model.block_stage(split)
    if cfg.stage_ends[s_k] == split and s_k in cfg.out_indices:
        outs[s_k] = x
    units = model.img_backbone.units()
    model._run_blocks(x, units, split + 1, len(units), outs)
    levels = model.img_neck([outs[s] for s in cfg.out_indices])
    mlvl = [f.view(1, cfg.num_cams, *f.shape[1:]) for f in levels]
    lidar2img, can_bus = inputs[n], inputs[n + 1]
    return mlvl, lidar2img, cfg.image_size, can_bus


@pytest.mark.parametrize("split", range(1, 17))
def test_onnx_vehicle_part_matches_torch(model, onnx_parts, split):
    """fp32 features of the ONNX vehicle part within 1e-4 of torch eager, at every split."""
    inputs = model.example_inputs(seed=2)
    ref = model.run_local(inputs, split, "fp32")
    got = PartsModel(model, onnx_parts).run_local(inputs, split, "fp32")
    assert list(got.tensors) == list(ref.tensors)
    for name in ref.tensors:
        assert got.tensors[name].shape == ref.tensors[name].shape
        assert got.tensors[name].dtype == torch.float32
        assert _max_diff(got.tensors[name], ref.tensors[name]) <= FP32_TOL


def _cloud_pairs(model, parts, split):
    """(reference, engine) graph outputs for one frame without and one with a previous BEV."""
    out = []
    for with_prev in (False, True):
        inputs = cloud_example(model, split, with_prev=with_prev, seed=split)
        with torch.inference_mode():
            ref = CloudPart(model, split)(*inputs)
        out.append((ref, parts.cloud(split, inputs)))
    return out


def _assert_detections_match(ref, got, max_num):
    bev_r, cls_r, box_r = ref
    bev_g, cls_g, box_g = got
    assert _max_diff(cls_r.sigmoid(), cls_g.sigmoid()) <= FP32_TOL  # scores before top-k
    assert _max_diff(box_r, box_g) <= FP32_TOL
    assert _max_diff(bev_r, bev_g) <= FP32_TOL
    top_r = cls_r.sigmoid().flatten().topk(max_num)
    top_g = cls_g.sigmoid().flatten().topk(max_num)
    assert torch.equal(top_r.indices, top_g.indices)


@pytest.mark.parametrize("graph", ["whole", "split"])
@pytest.mark.parametrize("split", CLOUD_SPLITS)
def test_onnx_cloud_part_matches_torch(model, onnx_parts, onnx_whole, split, graph):
    """Exported cloud parts in ONNX Runtime (the whole graph; the backbone graph with the head in
    torch), with and without a previous BEV: boxes and scores before top-k within 1e-4 of torch
    eager, the same top-k."""
    parts = onnx_whole if graph == "whole" else onnx_parts
    assert parts.describe()["cloud_graph"] == graph
    for ref, got in _cloud_pairs(model, parts, split):
        _assert_detections_match(ref, got, model.config.max_num)


def test_cloud_graph_defaults_and_refusal(model, onnx_parts):
    assert onnx_parts.cloud_graph == "split" and onnx_parts.describe()["fused_attention"] == "on"
    assert OnnxParts(model, provider="cuda").cloud_graph == "whole"  # no session opened yet
    with pytest.raises(ValueError, match="cloud_graph must be one of"):
        OnnxParts(model, cloud_graph="half")


@pytest.mark.parametrize("split", CLOUD_SPLITS)
def test_compiled_parts_match_torch(model, compiled_parts, split):
    """BatchNorm folding and channels-last keep both parts within 1e-4 of torch eager."""
    inputs = model.example_inputs(seed=4)
    ref = model.run_local(inputs, split, "fp32")
    got = PartsModel(model, compiled_parts).run_local(inputs, split, "fp32")
    for name in ref.tensors:
        assert _max_diff(got.tensors[name], ref.tensors[name]) <= FP32_TOL
    for ref_c, got_c in _cloud_pairs(model, compiled_parts, split):
        _assert_detections_match(ref_c, got_c, model.config.max_num)


def test_compiled_parts_use_the_fused_attention(compiled_parts):
    assert compiled_parts.describe()["fused_attention"] == "on"


def test_fold_batchnorm_removes_every_batchnorm(model):
    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.img_backbone.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.img_backbone.modules())


def _detections_close(a, b, tol):
    assert len(a) == len(b)
    assert np.array_equal(a.labels, b.labels)
    assert np.abs(a.scores - b.scores).max() <= tol
    assert np.abs(a.centers - b.centers).max() <= tol


@pytest.mark.parametrize("engine", ["onnx", "torch-compiled"])
def test_engine_run_cloud_with_history_matches_torch(model, onnx_parts, compiled_parts, engine):
    """Three frames of a scene (the second and third with a previous BEV) through run_cloud:
    the same detections as torch within 1e-4, and the same history kept."""
    parts = PartsModel(model, onnx_parts if engine == "onnx" else compiled_parts)
    h_ref, h_got = BEVHistory(), BEVHistory()
    for i, inputs in enumerate(frames(model, 3)):
        inputs = replace(inputs, meta=replace(inputs.meta, can_bus=_moved(inputs.meta, i)))
        feats = model.run_local(inputs, 7, "fp32")
        ref = model.run_cloud(feats, inputs.meta, 7, history=h_ref)
        got = parts.run_cloud(feats, inputs.meta, 7, history=h_got)
        _detections_close(ref, got, FP32_TOL)
        assert _max_diff(h_ref.prev_bev, h_got.prev_bev) <= FP32_TOL
    assert h_ref.prev_bev is not None


def _moved(meta, i):
    cb = meta.can_bus.copy()
    cb[:3] += (1.2 * i, 0.3 * i, 0.0)
    cb[-1] += 2.0 * i
    return cb


@pytest.mark.parametrize("precision", ["fp32", "fp16", "fp8"])
def test_engines_interoperate_on_the_wire(model, onnx_parts, precision):
    """An onnx vehicle's frame finished by the torch cloud, a torch vehicle's frame by the onnx
    cloud: both decode, and the detections agree with torch-to-torch within the precision's
    tolerance (the formats are identical; only the rounding point differs at fp16/fp8)."""
    tol = {"fp32": FP32_TOL, "fp16": 0.05, "fp8": 0.5}[precision]
    onnx_model = PartsModel(model, onnx_parts)
    inputs = model.example_inputs(seed=9)
    frames_out = {}
    for name, m in (("torch", model), ("onnx", onnx_model)):
        vp = VehiclePipeline(m, vehicle_id=3)
        frames_out[name] = vp.process(inputs, 8, precision, seq=1, capture_time=1.7e9).frame.data
        vp.close()
    header_sizes = {k: len(v) for k, v in frames_out.items()}
    assert header_sizes["torch"] > 0 and header_sizes["onnx"] > 0
    done = {}
    for vehicle in ("torch", "onnx"):
        for cloud_name, m in (("torch", model), ("onnx", onnx_model)):
            cp = CloudPipeline(m, FrameDecoder(allowed_shapes(model)))
            out = cp.process(frames_out[vehicle], keep_decoded=True)
            cp.close()
            assert out.header.precision == precision and out.header.split == 8
            done[(vehicle, cloud_name)] = out
    ref = done[("torch", "torch")]
    for key in (("onnx", "torch"), ("torch", "onnx")):
        got = done[key]
        assert {n: t.dtype for n, t in got.decoded.tensors.items()} == {
            n: t.dtype for n, t in ref.decoded.tensors.items()
        }
        assert np.abs(got.detections.scores - ref.detections.scores).max() <= tol


def test_onnx_onboard_matches_torch(model, onnx_parts):
    """The whole model (onboard): the vehicle part at the last block, then the cloud part."""
    inputs = model.example_inputs(seed=1)
    ref = model(inputs)
    got = PartsModel(model, onnx_parts)(inputs)
    _detections_close(ref, got, FP32_TOL)


def test_torch_parts_is_the_dense_reference(model):
    parts = TorchParts(model)
    inputs = cloud_example(model, 2, with_prev=True)
    with torch.inference_mode():
        ref = CloudPart(model, 2)(*inputs)
    for r, g in zip(ref, parts.cloud(2, inputs), strict=True):
        assert _max_diff(r, g) <= 1e-5


def test_onnx_cache_reuses_files(model, tmp_path):
    parts = OnnxParts(model, cache_dir=tmp_path)
    first = parts.prepare(2, "vehicle")
    files = sorted(tmp_path.glob("*.onnx"))
    assert len(files) == 1 and "test-vehicle-s2-fp32-" in files[0].name
    again = OnnxParts(model, cache_dir=tmp_path)
    mtime = files[0].stat().st_mtime_ns
    again.prepare(2, "vehicle")
    assert files[0].stat().st_mtime_ns == mtime  # read from the cache, not written again
    assert parts.prepare(2, "vehicle") == 0.0 and first > 0.0


def test_unknown_provider_and_part_are_refused(model):
    with pytest.raises(ValueError, match="provider must be one of"):
        OnnxParts(model, provider="tpu")
    with pytest.raises(ValueError, match="part must be one of"):
        CompiledParts(model, compile=False).prepare(1, "middle")


def test_node_engines_on_parts_models(model, request):
    """The nodes' engine classes on the onnx (vehicle) and torch-compiled (cloud) runtimes: a
    frame encoded, decoded and answered with a CPM; the settings name both engines."""
    from common.compute.runtimes import parts_model
    from common.compute.torch_engine import TorchCloudEngine, TorchVehicleEngine
    from vehicle.settings import VehicleSettings

    cache = request.config.cache.mkdir("onnx")
    vmodel = parts_model(model, "onnx", cache_dir=cache)
    source = iter([model.example_inputs(seed=s) for s in range(3)])
    vehicle = TorchVehicleEngine(
        vmodel, source, vehicle_id=4, hmac_key=None, history=BEVHistory(), name="onnx",
        clock=lambda: 1.7e9,
    )  # fmt: skip
    cloud = TorchCloudEngine(
        CloudPipeline(parts_model(model, "torch-compiled")), BEVHistory, name="torch-compiled"
    )
    res = vehicle.encode(seq=7, split=5, precision="fp16", capture_time=1.7e9, send_time=1.7e9)
    done = cloud.process(res.frame, 4)
    assert (done.vehicle_id, done.seq) == (4, 7) and done.cpm
    assert (
        vehicle.describe()["runtime"] == "onnx" and cloud.describe()["runtime"] == "torch-compiled"
    )
    assert VehicleSettings(insecure=True, engine="onnx", onnx_provider="cuda").engine == "onnx"


def test_warmup_builds_the_profile_splits(model, compiled_parts):
    """The engines build their parts at the profile's splits in warm-up, not at a first frame."""
    from common.adaptation.profile import load_profile
    from common.compute.runtimes import profile_splits
    from common.compute.torch_engine import TorchCloudEngine, TorchVehicleEngine

    parts = CompiledParts(model, compile=False)
    source = iter([model.example_inputs(seed=0)])
    vehicle = TorchVehicleEngine(
        PartsModel(model, parts), source, vehicle_id=1, hmac_key=None, history=None,
        warm_splits=(2, 6),
    )  # fmt: skip
    vehicle.warmup()
    assert {2, 6} <= set(parts._vehicle) and not parts._cloud
    cloud = TorchCloudEngine(CloudPipeline(PartsModel(model, parts)), BEVHistory, warm_splits=(4,))
    cloud.warmup()
    assert set(parts._cloud) == {4}
    assert profile_splits(load_profile("nano-cpu")) == (1, 2, 3, 4, 5)
