"""BEVFormer's detection head: ``pts_bbox_head`` = PerceptionTransformer (BEV encoder + decoder)
plus the learned BEV and object queries, the positional encoding and the per-layer
classification/regression branches (``with_box_refine=True``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from common.perception.model.decoder import DetectionTransformerDecoder, inverse_sigmoid
from common.perception.model.encoder import BEVFormerEncoder

CODE_SIZE = 10  # cx, cy, log w, log l, cz, log h, sin(yaw), cos(yaw), vx, vy
CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)


class LearnedPositionalEncoding(nn.Module):
    def __init__(self, num_feats: int, rows: int, cols: int) -> None:
        super().__init__()
        self.row_embed = nn.Embedding(rows, num_feats)
        self.col_embed = nn.Embedding(cols, num_feats)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self, h: int, w: int) -> torch.Tensor:
        """(H*W, 2 * num_feats): column (x) features first, then row (y) features."""
        x = self.col_embed.weight[:w]
        y = self.row_embed.weight[:h]
        pos = torch.cat([x[None].expand(h, w, -1), y[:, None].expand(h, w, -1)], -1)
        return pos.reshape(h * w, -1)


def rotate_bev(bev: torch.Tensor, angle_deg: torch.Tensor, center, h: int, w: int) -> torch.Tensor:
    """Rotate each (H, W) BEV map counter-clockwise by ``angle_deg`` about ``center`` (x, y in
    pixel units, pixel i spanning [i, i+1)), nearest neighbour, zeros outside (as torchvision's
    ``rotate`` which BEVFormer calls). bev (B, H*W, C) -> (B, H*W, C)."""
    b, _, c = bev.shape
    img = bev.transpose(1, 2).reshape(b, c, h, w)
    theta = torch.deg2rad(angle_deg.to(torch.float64))
    cos, sin = theta.cos(), theta.sin()
    cx, cy = float(center[0]), float(center[1])
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64, device=bev.device) + 0.5,
        torch.arange(w, dtype=torch.float64, device=bev.device) + 0.5,
        indexing="ij",
    )
    du, dv = u - cx, v - cy
    su = cos[:, None, None] * du - sin[:, None, None] * dv + cx
    sv = sin[:, None, None] * du + cos[:, None, None] * dv + cy
    grid = torch.stack([su / w * 2 - 1, sv / h * 2 - 1], -1).to(bev.dtype)
    out = F.grid_sample(img, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    return out.reshape(b, c, h * w).transpose(1, 2)


class PerceptionTransformer(nn.Module):
    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dims
        self.encoder = BEVFormerEncoder(cfg)
        self.decoder = DetectionTransformerDecoder(cfg)
        if cfg.num_levels > cfg.num_feature_levels:
            raise ValueError(
                f"{cfg.num_levels} FPN levels need num_feature_levels >= {cfg.num_levels}"
            )
        # One row per feature level the transformer supports (4 in every official config, also
        # where the FPN has a single output); level l adds row l.
        self.level_embeds = nn.Parameter(torch.empty(cfg.num_feature_levels, d).normal_())
        self.cams_embeds = nn.Parameter(torch.empty(cfg.num_cams, d).normal_())
        self.reference_points = nn.Linear(d, 3)
        self.can_bus_mlp = nn.Sequential(
            nn.Linear(cfg.can_bus_dims, d // 2),
            nn.ReLU(inplace=True),
            nn.Linear(d // 2, d),
            nn.ReLU(inplace=True),
        )
        self.can_bus_mlp.add_module("norm", nn.LayerNorm(d))
        for m in [self.reference_points, self.can_bus_mlp[0], self.can_bus_mlp[2]]:
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)

    def bev_shift(self, can_bus: torch.Tensor) -> torch.Tensor:
        """(B, 2) shift of the previous BEV in grid fractions (x, y) from the ego motion."""
        cfg = self.cfg
        cb = can_bus.to(torch.float64)
        dx, dy = cb[:, 0], cb[:, 1]
        ego_angle = cb[:, -2] / math.pi * 180
        grid_y = (cfg.pc_range[4] - cfg.pc_range[1]) / cfg.bev_h
        grid_x = (cfg.pc_range[3] - cfg.pc_range[0]) / cfg.bev_w
        length = torch.sqrt(dx**2 + dy**2)
        bev_angle = ego_angle - torch.atan2(dy, dx) / math.pi * 180
        shift_y = length * torch.cos(bev_angle / 180 * math.pi) / grid_y / cfg.bev_h
        shift_x = length * torch.sin(bev_angle / 180 * math.pi) / grid_x / cfg.bev_w
        return torch.stack([shift_x, shift_y], -1)

    def align_prev(self, can_bus: torch.Tensor, prev: torch.Tensor | None):
        """The previous BEV rotated by the ego yaw change (or None) and the (B, 2) shift: the
        temporal alignment, done before the encoder (outside an exported graph)."""
        cfg = self.cfg
        shift = self.bev_shift(can_bus)
        if prev is not None:
            prev = rotate_bev(prev, can_bus[:, -1], cfg.rotate_center, cfg.bev_h, cfg.bev_w)
        return prev, shift

    def get_bev_features(self, mlvl_feats, bev_queries, bev_pos, lidar2img, img_hw, can_bus, prev):
        prev, shift = self.align_prev(can_bus, prev)
        return self.encode_bev(
            mlvl_feats, bev_queries, bev_pos, lidar2img, img_hw, can_bus, prev, shift
        )

    def encode_bev(
        self, mlvl_feats, bev_queries, bev_pos, lidar2img, img_hw, can_bus, prev, shift,
        has_prev=None,
    ):  # fmt: skip
        """The BEV encoder on an aligned previous BEV (see :meth:`align_prev`)."""
        b = mlvl_feats[0].shape[0]
        q = bev_queries[None].expand(b, -1, -1)
        q = q + self.can_bus_mlp(can_bus.to(q.dtype))[:, None, :]
        flat, shapes = [], []
        for lvl, feat in enumerate(mlvl_feats):
            h, w = feat.shape[-2:]
            f = feat.flatten(3).transpose(2, 3)  # (B, cams, h*w, C)
            f = (
                f
                + self.cams_embeds[None, :, None, :]
                + self.level_embeds[None, None, lvl : lvl + 1]
            )
            flat.append(f)
            shapes.append((h, w))
        feats = torch.cat(flat, 2)
        pos = bev_pos[None].expand(b, -1, -1)
        return self.encoder(q, pos, feats, shapes, lidar2img, img_hw, prev, shift, has_prev)


class BEVFormerHead(nn.Module):
    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dims
        self.transformer = PerceptionTransformer(cfg)
        self.bev_embedding = nn.Embedding(cfg.bev_h * cfg.bev_w, d)
        self.query_embedding = nn.Embedding(cfg.num_query, d * 2)
        self.positional_encoding = LearnedPositionalEncoding(d // 2, cfg.bev_h, cfg.bev_w)
        self.cls_branches = nn.ModuleList(self._cls_branch(d) for _ in range(cfg.decoder_layers))
        self.reg_branches = nn.ModuleList(self._reg_branch(d) for _ in range(cfg.decoder_layers))
        self.code_weights = nn.Parameter(torch.tensor(CODE_WEIGHTS), requires_grad=False)

    def _cls_branch(self, d: int) -> nn.Sequential:
        layers: list[nn.Module] = []
        for _ in range(2):
            layers += [nn.Linear(d, d), nn.LayerNorm(d), nn.ReLU(inplace=True)]
        layers.append(nn.Linear(d, self.cfg.num_classes))
        nn.init.constant_(layers[-1].bias, -math.log((1 - 0.01) / 0.01))
        return nn.Sequential(*layers)

    def _reg_branch(self, d: int) -> nn.Sequential:
        layers: list[nn.Module] = []
        for _ in range(2):
            layers += [nn.Linear(d, d), nn.ReLU()]
        layers.append(nn.Linear(d, CODE_SIZE))
        return nn.Sequential(*layers)

    def forward(self, mlvl_feats, lidar2img, img_hw, can_bus, prev_bev):
        """Returns the BEV (B, H*W, C), class logits (B, Q, K) and boxes (B, Q, 10) whose
        centre is in metres in the LiDAR frame and the rest as BEVFormer codes them."""
        prev, shift = self.transformer.align_prev(can_bus, prev_bev)
        return self.forward_aligned(mlvl_feats, lidar2img, img_hw, can_bus, prev, shift)

    def forward_aligned(self, mlvl_feats, lidar2img, img_hw, can_bus, prev, shift, has_prev=None):
        """:meth:`forward` after the temporal alignment (``transformer.align_prev``): ``prev``
        already rotated, ``shift`` (B, 2); ``has_prev`` (B,) bool marks which samples' ``prev``
        is real when one is given for the whole batch (the exported graphs' form)."""
        cfg = self.cfg
        bev = self._bev(mlvl_feats, lidar2img, img_hw, can_bus, prev, shift, has_prev)
        query_pos, query = self._queries(self.query_embedding.weight, bev.shape[0])
        reference = self.transformer.reference_points(query_pos).sigmoid()
        hs, ref_in, reg = self.transformer.decoder(
            query, query_pos, bev, reference, self.reg_branches, (cfg.bev_h, cfg.bev_w)
        )
        return bev, self.cls_branches[-1](hs), self.boxes(reg, ref_in)

    def forward_train(
        self, mlvl_feats, lidar2img, img_hw, can_bus, prev, has_prev=None, extra_queries=None,
        groups: int = 1,
    ):  # fmt: skip
        """Every decoder layer's outputs, for the loss (upstream's ``all_cls_scores`` and
        ``all_bbox_preds``): the BEV (B, H*W, C), class logits (L, B, G*Q, K) and boxes
        (L, B, G*Q, 10). ``extra_queries`` ((G-1)*Q, 2C) are the query embeddings of groups
        1..G-1 (Group DETR), which only training has; group 0 is ``query_embedding``."""
        cfg = self.cfg
        bev = self.encode(mlvl_feats, lidar2img, img_hw, can_bus, prev, has_prev)
        weight = self.query_embedding.weight
        if extra_queries is not None:
            weight = torch.cat([weight, extra_queries], 0)
        query_pos, query = self._queries(weight, bev.shape[0])
        reference = self.transformer.reference_points(query_pos).sigmoid()
        layers = self.transformer.decoder.layers_out(
            query, query_pos, bev, reference, self.reg_branches, (cfg.bev_h, cfg.bev_w), groups
        )
        cls = torch.stack([self.cls_branches[i](hs) for i, (hs, _, _) in enumerate(layers)])
        boxes = torch.stack([self.boxes(reg, ref_in) for _, ref_in, reg in layers])
        return bev, cls, boxes

    def encode(self, mlvl_feats, lidar2img, img_hw, can_bus, prev, has_prev=None):
        """The BEV alone (upstream's ``only_bev=True``): temporal alignment and the encoder."""
        prev, shift = self.transformer.align_prev(can_bus, prev)
        return self._bev(mlvl_feats, lidar2img, img_hw, can_bus, prev, shift, has_prev)

    def _bev(self, mlvl_feats, lidar2img, img_hw, can_bus, prev, shift, has_prev):
        cfg = self.cfg
        bev_pos = self.positional_encoding(cfg.bev_h, cfg.bev_w)
        return self.transformer.encode_bev(
            mlvl_feats, self.bev_embedding.weight, bev_pos, lidar2img, img_hw, can_bus, prev,
            shift, has_prev,
        )  # fmt: skip

    def _queries(self, weight: torch.Tensor, b: int):
        """(query_pos, query), each (B, Q, C), from query embeddings (Q, 2C)."""
        query_pos, query = torch.split(weight, self.cfg.embed_dims, dim=1)
        return query_pos[None].expand(b, -1, -1), query[None].expand(b, -1, -1)

    def boxes(self, reg: torch.Tensor, ref_in: torch.Tensor) -> torch.Tensor:
        """A layer's regression and its input reference points -> boxes (..., 10): the centre
        in metres in the LiDAR frame, the rest as BEVFormer codes them."""
        cfg = self.cfg
        ref = inverse_sigmoid(ref_in)
        lo = reg.new_tensor(cfg.pc_range[:3])
        span = reg.new_tensor(cfg.pc_range[3:]) - lo
        cx = (reg[..., 0:1] + ref[..., 0:1]).sigmoid() * span[0] + lo[0]
        cy = (reg[..., 1:2] + ref[..., 1:2]).sigmoid() * span[1] + lo[1]
        cz = (reg[..., 4:5] + ref[..., 2:3]).sigmoid() * span[2] + lo[2]
        return torch.cat([cx, cy, reg[..., 2:4], cz, reg[..., 5:]], -1)
