"""Building blocks of the BEVFormer port: DCNv2, deformable attention, BEV rotation, FrameMeta."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.perception.model import FrameMeta, FrameMetaError, build_model
from common.perception.model.attention import ms_deform_attn
from common.perception.model.dcn import ModulatedDeformConv2d
from common.perception.model.head import rotate_bev
from common.perception.model.inputs import normalize_images


def test_dcn_zero_offsets_is_half_a_convolution():
    torch.manual_seed(0)
    dcn = ModulatedDeformConv2d(4, 5, 3, stride=2, padding=1)
    x = torch.randn(2, 4, 9, 11)
    ref = F.conv2d(x, dcn.weight, stride=2, padding=1)
    torch.testing.assert_close(dcn(x), 0.5 * ref, rtol=1e-5, atol=1e-5)


def test_dcn_offset_layout_dy_dx_pairs_then_mask():
    torch.manual_seed(1)
    dcn = ModulatedDeformConv2d(3, 2, 3, stride=1, padding=1)
    bias = torch.zeros(27)
    bias[1:18:2] = 1.0  # dx = +1 for all nine taps (channels 2k+1), dy = 0 (channels 2k)
    bias[18:] = 30.0  # mask = sigmoid(30) = 1
    with torch.no_grad():
        dcn.conv_offset.bias.copy_(bias)
    x = torch.randn(1, 3, 6, 7)
    # every tap one pixel to the right: like padding 0 on the left and 2 on the right
    shifted_ref = F.conv2d(F.pad(x, (0, 2, 1, 1)), dcn.weight)
    torch.testing.assert_close(dcn(x), shifted_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_dcn_low_precision_samples_at_float32_positions(dtype):
    torch.manual_seed(2)
    dcn = ModulatedDeformConv2d(8, 8, 3, stride=1, padding=1)
    with torch.no_grad():
        dcn.conv_offset.weight.normal_(0, 0.05)
        dcn.conv_offset.bias.uniform_(-3, 3)
    x = torch.randn(1, 8, 20, 400)
    ref = dcn(x)
    low = dcn.to(dtype)(x.to(dtype)).float()
    err = (low - ref).abs().max() / ref.abs().max()
    assert err < (5e-3 if dtype == torch.float16 else 3e-2), err


def _bilinear_ref(img: np.ndarray, x: float, y: float) -> np.ndarray:
    """img (D, H, W); (x, y) in [0, 1] with align_corners=False; zeros outside."""
    d, h, w = img.shape
    px, py = x * w - 0.5, y * h - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = np.zeros(d)
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            if 0 <= yy < h and 0 <= xx < w:
                out += img[:, yy, xx] * (1 - abs(px - xx)) * (1 - abs(py - yy))
    return out


def test_ms_deform_attn_matches_a_direct_sum():
    g = torch.Generator().manual_seed(0)
    shapes = [(4, 5), (2, 3)]
    n, m, d, q, p = 2, 2, 3, 4, 3
    s = sum(h * w for h, w in shapes)
    value = torch.randn(n, s, m, d, generator=g, dtype=torch.float64)
    locs = torch.rand(n, q, m, len(shapes), p, 2, generator=g, dtype=torch.float64) * 1.2 - 0.1
    wts = torch.rand(n, q, m, len(shapes), p, generator=g, dtype=torch.float64)
    out = ms_deform_attn(value, shapes, locs, wts).numpy()
    ref = np.zeros((n, q, m * d))
    starts = [0, shapes[0][0] * shapes[0][1]]
    for b in range(n):
        for qi in range(q):
            for h in range(m):
                acc = np.zeros(d)
                for lv, (hh, ww) in enumerate(shapes):
                    img = (
                        value[b, starts[lv] : starts[lv] + hh * ww, h].numpy().T.reshape(d, hh, ww)
                    )
                    for pi in range(p):
                        x, y = locs[b, qi, h, lv, pi].tolist()
                        acc += float(wts[b, qi, h, lv, pi]) * _bilinear_ref(img, x, y)
                ref[b, qi, h * d : (h + 1) * d] = acc
    np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-10)


def test_rotate_bev_is_counter_clockwise_about_the_centre():
    h = w = 6
    img = torch.arange(h * w, dtype=torch.float32).view(1, 1, h, w)
    bev = img.view(1, 1, h * w).transpose(1, 2)  # (1, H*W, 1)
    out = rotate_bev(bev, torch.tensor([90.0]), (3.0, 3.0), h, w).transpose(1, 2).view(1, 1, h, w)
    torch.testing.assert_close(out, torch.rot90(img, 1, dims=(-2, -1)))  # numpy-style CCW
    same = rotate_bev(bev, torch.tensor([0.0]), (3.0, 3.0), h, w)
    torch.testing.assert_close(same, bev)


@pytest.fixture(scope="module")
def meta() -> FrameMeta:
    return build_model("test").example_inputs(seed=4).meta


def test_frame_meta_wire_roundtrip_through_msgpack(meta):
    wire = meta.to_wire()
    back = FrameMeta.from_wire(msgpack.unpackb(msgpack.packb(wire), strict_map_key=True))
    for key, value in meta.to_wire().items():
        assert back.to_wire()[key] == value
    assert back.num_cams == 6


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("lidar2img", [[0.0] * 4] * 4, "shape"),
        ("lidar2img", "abc", "lidar2img"),
        ("img_shape", [64.5, 96], "integers"),
        ("img_shape", [0, 96], "1..16384"),
        ("ego2global_translation", [0.0, float("nan"), 0.0], "non-finite"),
        ("ego2global_rotation", [2.0, 0.0, 0.0, 0.0], "unit quaternion"),
        ("can_bus", [0.0] * 17, "shape"),
        ("can_bus", [1e30] + [0.0] * 17, "beyond"),
        ("scene_token", 5, "string"),
        ("timestamp", "now", "finite"),
        ("timestamp", float("inf"), "finite"),
        ("lidar2ego", [[1.0, 0.0], [0.0, 1.0]], "shape"),
    ],
)
def test_frame_meta_from_wire_names_the_bad_field(meta, field, value, match):
    wire = dict(meta.to_wire(), **{field: value})
    with pytest.raises(FrameMetaError, match=match) as err:
        FrameMeta.from_wire(wire)
    assert err.value.field == field and isinstance(err.value, ValueError)


def test_frame_meta_accepts_numpy_scalars(meta):
    d = meta._as_dict()
    d.update(img_shape=tuple(np.int64(v) for v in d["img_shape"]), timestamp=np.float32(1.5))
    m = FrameMeta(**d)
    assert m.to_wire()["img_shape"] == list(meta.img_shape) and m.timestamp == 1.5
    assert all(type(v) is int for v in m.to_wire()["img_shape"])


def test_frame_meta_missing_unknown_and_non_mapping(meta):
    wire = meta.to_wire()
    del wire["can_bus"]
    with pytest.raises(FrameMetaError, match="can_bus"):
        FrameMeta.from_wire(wire)
    with pytest.raises(FrameMetaError, match="unknown"):
        FrameMeta.from_wire(dict(meta.to_wire(), extra=1))
    with pytest.raises(FrameMetaError, match="mapping"):
        FrameMeta.from_wire([1, 2])
    no_l2e = meta.to_wire()
    del no_l2e["lidar2ego"]
    np.testing.assert_array_equal(FrameMeta.from_wire(no_l2e).lidar2ego, np.eye(4))


def test_example_rig_projects_the_bev_into_the_cameras():
    from common.perception.model.encoder import point_sampling, reference_points_3d

    model = build_model("test")
    cfg = model.config
    meta = model.example_inputs().meta
    ref = reference_points_3d(cfg.bev_h, cfg.bev_w, 8.0, 4, 1, "cpu", torch.float32)
    _, mask = point_sampling(
        ref, cfg.pc_range, torch.from_numpy(meta.lidar2img[None]), cfg.image_size
    )
    seen = mask.any(-1)  # (1, cams, Q)
    assert seen.any(1).float().mean() > 0.9  # nearly every pillar is seen by some camera
    assert (seen.float().mean(-1) > 0.05).all()  # every camera sees part of the grid


def test_normalize_images_caffe_and_torchvision():
    rgb = np.full((6, 10, 12, 3), 100.0)
    rgb[..., 0] = 200.0
    caffe = normalize_images(rgb, ((103.53, 116.28, 123.675), (1.0, 1.0, 1.0), False), (32, 32))
    assert caffe.shape == (6, 3, 32, 32)
    assert caffe[0, 2, 0, 0] == pytest.approx(200 - 123.675, abs=1e-3)  # R went to channel 2 (BGR)
    assert caffe[0, 0, 20, 20] == 0.0  # padding
    tv = normalize_images(rgb, ((123.675, 116.28, 103.53), (58.395, 57.12, 57.375), True), (10, 12))
    assert tv[0, 0, 0, 0] == pytest.approx((200 - 123.675) / 58.395, rel=1e-5)
