"""bevsplit's BEVFormer head against a literal port of the official inference code
(``tests/reference/``), on seeded random weights loaded into both from one state dict.

The head runs from the multi-level FPN features to the NMS-free coder: temporal self-attention
(with and without a previous BEV, the previous BEV rotated about an off-centre point and shifted by
the ego motion; both the 2022 in-place shift and the 2023 clone), spatial cross-attention, the
decoder with iterative box refinement and the top-k decoding. A non-square BEV grid checks that
rows and columns are not swapped anywhere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from reference.bevformer import NMSFreeCoder, build_head

from common.perception.model.bevformer import BEVFormer
from common.perception.model.coder import decode
from common.perception.model.configs import CONFIGS, TemporalShift

# Measured (CPU, float32, torch 2.13), largest over the four cases: BEV features 1.3e-6, logits
# 2.2e-6, boxes 3.8e-5 m (centres span 102.4 m: about float32's resolution there).
BEV_TOL, LOGIT_TOL, BOX_TOL = 1e-5, 1e-5, 2e-4

CFG = CONFIGS["test"].replace(bev_h=6, bev_w=8, rotate_center=(2.5, 4.5), num_query=30, max_num=25)


def _upstream_numbers(cfg) -> dict:
    keys = (
        "embed_dims",
        "num_heads",
        "ffn_dims",
        "num_levels",
        "num_cams",
        "pc_range",
        "bev_h",
        "bev_w",
        "encoder_layers",
        "decoder_layers",
        "num_points_in_pillar",
        "sca_points",
        "tsa_points",
        "decoder_points",
        "num_query",
        "num_classes",
        "rotate_center",
    )
    return {k: getattr(cfg, k) for k in keys}


def _perturbed(model: torch.nn.Module, seed: int) -> None:
    """Non-trivial weights: every tensor of the head moved off its (often zero) initialisation."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("pts_bbox_head.") and not name.endswith("code_weights"):
                p.add_(0.15 * torch.randn(p.shape, generator=gen))


def _case(shift: TemporalShift, with_prev: bool, seed: int = 3):
    cfg = CFG.replace(temporal_shift=shift)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        ours = BEVFormer(cfg)
    _perturbed(ours, seed)
    head_state = {
        k[len("pts_bbox_head.") :]: v
        for k, v in ours.state_dict().items()
        if k.startswith("pts_bbox_head.")
    }
    ref = build_head(_upstream_numbers(cfg), clone_shift=shift == TemporalShift.V2_2023)
    ref.load_state_dict(head_state, strict=True)  # the key map: every name, every shape

    meta = ours.example_inputs(seed=seed).meta
    gen = torch.Generator().manual_seed(seed)
    mlvl = []
    for s in cfg.out_indices:
        _, h, w = ours.stage_shape(s)
        mlvl.append((h, w))
    mlvl.append(((mlvl[-1][0] + 1) // 2, (mlvl[-1][1] + 1) // 2))  # the extra FPN level
    feats = [torch.randn(1, cfg.num_cams, cfg.embed_dims, h, w, generator=gen) for h, w in mlvl]
    can_bus = np.asarray(meta.can_bus, dtype=np.float64).copy()
    can_bus[:3] = (1.3, -0.7, 0.0)  # ego moved 1.5 m since the previous frame
    can_bus[-2] = 0.9  # its heading, rad
    can_bus[-1] = 23.0  # the yaw change, degrees: the previous BEV is rotated by it
    prev = (
        torch.randn(1, cfg.bev_h * cfg.bev_w, cfg.embed_dims, generator=gen) if with_prev else None
    )
    img_shape = (*cfg.image_size, 3)
    img_metas = [
        {"can_bus": can_bus, "lidar2img": list(meta.lidar2img), "img_shape": [img_shape] * 6}
    ]
    with torch.inference_mode():
        bev, cls, boxes = ours.pts_bbox_head(
            feats,
            torch.from_numpy(np.asarray(meta.lidar2img)[None]).float(),
            cfg.image_size,
            torch.from_numpy(can_bus[None]).float(),
            None if prev is None else prev.clone(),
        )
        outs = ref(feats, img_metas, None if prev is None else prev.permute(1, 0, 2).clone())
    return cfg, (bev, cls, boxes), outs


CASES = [(s, p) for s in (TemporalShift.V1_2022, TemporalShift.V2_2023) for p in (False, True)]


@pytest.mark.parametrize(("shift", "with_prev"), CASES)
def test_head_matches_the_official_port(shift, with_prev):
    cfg, (bev, cls, boxes), outs = _case(shift, with_prev)
    ref_bev = outs["bev_embed"].permute(1, 0, 2)
    ref_cls, ref_boxes = outs["all_cls_scores"][-1], outs["all_bbox_preds"][-1]
    d_bev = (bev - ref_bev).abs().max().item()
    d_cls = (cls - ref_cls).abs().max().item()
    d_box = (boxes - ref_boxes).abs().max().item()
    print(f"{shift} prev={with_prev}: bev {d_bev:.2e}, logits {d_cls:.2e}, boxes {d_box:.2e}")
    assert d_bev < BEV_TOL and d_cls < LOGIT_TOL and d_box < BOX_TOL
    assert ref_bev.abs().mean() > 0.1 and ref_cls.std() > 0.1  # not a degenerate output

    # The NMS-free coder: the same top-k, labels and boxes (identity lidar2ego: LiDAR frame).
    det = decode(cls, boxes, cfg, [np.eye(4)])[0]
    coder = NMSFreeCoder(list(cfg.pc_range), list(cfg.post_center_range), cfg.max_num, 10)
    want = coder.decode(outs)[0]
    np.testing.assert_array_equal(det.labels, want["labels"].numpy())
    np.testing.assert_allclose(det.scores, want["scores"].numpy(), atol=1e-5)
    b = want["bboxes"].double().numpy()
    np.testing.assert_allclose(det.centers, b[:, 0:3], atol=BOX_TOL)
    np.testing.assert_allclose(det.sizes, b[:, 3:6], rtol=1e-4)
    heading = (-b[:, 6] - math.pi / 2 + math.pi) % (2 * math.pi) - math.pi  # mmdet3d 0.x yaw
    dyaw = (det.yaw - heading + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-4)
    np.testing.assert_allclose(det.velocity, b[:, 7:9], atol=1e-4)


def test_the_two_shifts_differ_and_the_port_tells_them_apart():
    """The option is not a no-op: with a previous BEV and motion the 2022 and 2023 BEVs differ,
    and each matches its own reference, not the other's."""
    _, (bev22, _, _), ref22 = _case(TemporalShift.V1_2022, True)
    _, (bev23, _, _), ref23 = _case(TemporalShift.V2_2023, True)
    assert (bev22 - bev23).abs().max() > 1e-2
    assert (bev22 - ref23["bev_embed"].permute(1, 0, 2)).abs().max() > 1e-2
    assert (bev23 - ref22["bev_embed"].permute(1, 0, 2)).abs().max() > 1e-2
