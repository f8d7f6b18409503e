"""BEVFormer's encoder: layers of temporal self-attention, spatial cross-attention and an FFN.

Reference points: a pillar of ``num_points_in_pillar`` heights per BEV cell (3D, for the cameras)
and the cell centre (2D, for the temporal attention), as ``BEVFormerEncoder.get_reference_points``.
BEV cell (row i, column j) is query ``i * bev_w + j``; columns run along the LiDAR x axis and rows
along y, both from the point-cloud range's minimum.
"""

from __future__ import annotations

import torch
from torch import nn

from common.perception.model.attention import SpatialCrossAttention, TemporalSelfAttention
from common.perception.model.configs import TemporalShift


class FFN(nn.Module):
    """mmcv's FFN: ``layers = [[Linear, ReLU, Dropout], Linear, Dropout]`` plus the identity."""

    def __init__(self, dims: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(dims, hidden), nn.ReLU(inplace=True), nn.Dropout(0.1)),
            nn.Linear(hidden, dims),
            nn.Dropout(0.1),
        )
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class BEVFormerLayer(nn.Module):
    """('self_attn', 'norm', 'cross_attn', 'norm', 'ffn', 'norm')."""

    def __init__(
        self, dims: int, heads: int, ffn: int, levels: int, sca_points: int, tsa_points: int
    ):
        super().__init__()
        self.attentions = nn.ModuleList(
            [
                TemporalSelfAttention(dims, heads, 1, tsa_points),
                SpatialCrossAttention(dims, heads, levels, sca_points),
            ]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(dims, ffn)])

    def forward(
        self, query, bev_pos, value, ref_2d, feats, ref_cam, bev_mask, shapes, bev_hw, has_prev=None
    ):
        q = self.norms[0](self.attentions[0](query, bev_pos, value, ref_2d, bev_hw, has_prev))
        q = self.norms[1](self.attentions[1](q, feats, ref_cam, bev_mask, shapes))
        return self.norms[2](self.ffns[0](q))


def reference_points_3d(h, w, z_range, num_z, bs, device, dtype) -> torch.Tensor:
    """(B, D, H*W, 3) normalised (x, y, z) pillar points."""
    zs = torch.linspace(0.5, z_range - 0.5, num_z, dtype=dtype, device=device) / z_range
    xs = torch.linspace(0.5, w - 0.5, w, dtype=dtype, device=device) / w
    ys = torch.linspace(0.5, h - 0.5, h, dtype=dtype, device=device) / h
    ref = torch.stack(
        [
            xs.view(1, 1, w).expand(num_z, h, w),
            ys.view(1, h, 1).expand(num_z, h, w),
            zs.view(num_z, 1, 1).expand(num_z, h, w),
        ],
        -1,
    ).reshape(num_z, h * w, 3)
    return ref[None].expand(bs, num_z, h * w, 3)


def reference_points_2d(h, w, bs, device, dtype) -> torch.Tensor:
    """(B, H*W, 1, 2) normalised (x, y) cell centres."""
    ys, xs = torch.meshgrid(
        torch.linspace(0.5, h - 0.5, h, dtype=dtype, device=device) / h,
        torch.linspace(0.5, w - 0.5, w, dtype=dtype, device=device) / w,
        indexing="ij",
    )
    ref = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)
    return ref[None, :, None, :].expand(bs, h * w, 1, 2)


def point_sampling(ref_3d, pc_range, lidar2img, img_hw):
    """Project pillar points into every camera.

    ref_3d (B, D, Q, 3) normalised; lidar2img (B, N, 4, 4). Returns the normalised image points
    (B, N, Q, D, 2) and the hit mask (B, N, Q, D): in front of the camera and inside the image.
    """
    lo = ref_3d.new_tensor(pc_range[:3])
    hi = ref_3d.new_tensor(pc_range[3:])
    pts = ref_3d * (hi - lo) + lo
    pts = torch.cat([pts, torch.ones_like(pts[..., :1])], -1).to(torch.float32)
    cam = torch.einsum("bnij,bdqj->bndqi", lidar2img.to(torch.float32), pts)
    eps = 1e-5
    depth = cam[..., 2:3]
    mask = depth > eps
    xy = cam[..., 0:2] / torch.maximum(depth, torch.full_like(depth, eps))
    xy = xy / xy.new_tensor([img_hw[1], img_hw[0]])
    mask = (
        mask
        & (xy[..., 1:2] > 0.0)
        & (xy[..., 1:2] < 1.0)
        & (xy[..., 0:1] < 1.0)
        & (xy[..., 0:1] > 0.0)
    )
    mask = torch.nan_to_num(mask.float()).bool().squeeze(-1)
    return xy.permute(0, 1, 3, 2, 4), mask.permute(0, 1, 3, 2)


class BEVFormerEncoder(nn.Module):
    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(
            BEVFormerLayer(
                cfg.embed_dims,
                cfg.num_heads,
                cfg.ffn_dims,
                cfg.num_levels,
                cfg.sca_points,
                cfg.tsa_points,
            )
            for _ in range(cfg.encoder_layers)
        )

    def forward(
        self, bev_query, bev_pos, feats, shapes, lidar2img, img_hw, prev_bev, shift, has_prev=None
    ):
        """bev_query/bev_pos/prev_bev (B, Q, C); feats (B, cams, S, C); shift (B, 2).

        The previous BEV's reference points move by ``shift``; with ``cfg.temporal_shift`` 2022 the
        current query's move too (see :class:`~common.perception.model.configs.TemporalShift`).
        ``has_prev`` (B,) bool, with a ``prev_bev`` for the whole batch: per sample, whether its
        previous BEV is real (True) or a placeholder to ignore (False: as ``prev_bev=None``; under
        2022 both halves are then the shifted points, as without a previous BEV).
        """
        cfg = self.cfg
        b, dev, dt = bev_query.shape[0], bev_query.device, bev_query.dtype
        h, w = cfg.bev_h, cfg.bev_w
        z_range = cfg.pc_range[5] - cfg.pc_range[2]
        ref_3d = reference_points_3d(h, w, z_range, cfg.num_points_in_pillar, b, dev, dt)
        ref_2d = reference_points_2d(h, w, b, dev, dt)
        ref_cam, bev_mask = point_sampling(ref_3d, cfg.pc_range, lidar2img, img_hw)
        ref_cam = ref_cam.to(dt)
        nq = h * w
        shifted = ref_2d + shift[:, None, None, :].to(dt)
        if cfg.temporal_shift == TemporalShift.V1_2022:
            # The released checkpoints' code shifted ref_2d in place: both halves move.
            ref_2d = shifted
        if prev_bev is not None:
            value = torch.stack([prev_bev, bev_query], 1).reshape(b * 2, nq, -1)
            if has_prev is not None:
                shifted = torch.where(has_prev.view(b, 1, 1, 1), shifted, ref_2d)
            hybrid = torch.stack([shifted, ref_2d], 1).reshape(b * 2, nq, 1, 2)
        else:
            value = None
            hybrid = torch.stack([ref_2d, ref_2d], 1).reshape(b * 2, nq, 1, 2)
        out = bev_query
        for layer in self.layers:
            out = layer(
                out, bev_pos, value, hybrid, feats, ref_cam, bev_mask, shapes, (h, w), has_prev
            )
        return out
