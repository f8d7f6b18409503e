"""Multi-scale deformable attention (Zhu et al., Deformable DETR) in pure torch, and the three
BEVFormer attention modules built on it.

:func:`deform_attend` places the sampling points (reference points plus offsets) and weighs them
(a softmax of the logits); :func:`ms_deform_attn` samples every level with ``grid_sample`` (bilinear, zeros outside,
``align_corners=False``: the semantics of mmcv's ``multi_scale_deformable_attn_pytorch``) and sums
the samples weighted by the attention weights, level by level and in query chunks so that the
sampled tensor stays bounded (the base configuration's spatial cross-attention would otherwise
need several GB). Parameter names follow BEVFormer's modules so checkpoints map one to one.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

#: value (N, S, M, D), level shapes, reference points, offsets, logits -> (N, Q, M * D):
#: :func:`deform_attend`'s signature. The modules below call it through their ``attend``
#: attribute, which an engine may set on its own copy of the model to a faster implementation of
#: the same function.
Attend = Callable[
    [torch.Tensor, list[tuple[int, int]], torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor
]

# Largest sampled tensor (elements) materialised at once: 32 M floats = 128 MB in float32.
MAX_SAMPLE_ELEMENTS = 32 * 1024 * 1024


def ms_deform_attn(
    value: torch.Tensor,
    shapes: list[tuple[int, int]],
    locations: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """value (N, S, M, D); locations (N, Q, M, L, P, 2) in [0, 1] (x, y); weights (N, Q, M, L, P).

    Returns (N, Q, M * D), heads major (as mmcv).
    """
    n, s, m, d = value.shape
    q, nl, p = locations.shape[1], locations.shape[3], locations.shape[4]
    if sum(h * w for h, w in shapes) != s or nl != len(shapes):
        raise ValueError(f"spatial shapes {shapes} do not match {s} values and {nl} levels")
    levels = []
    start = 0
    for h, w in shapes:
        levels.append(value[:, start : start + h * w].permute(0, 2, 3, 1).reshape(n * m, d, h, w))
        start += h * w
    grids = (locations * 2.0 - 1.0).permute(0, 2, 1, 3, 4, 5).reshape(n * m, q, nl, p, 2)
    wts = weights.permute(0, 2, 1, 3, 4).reshape(n * m, 1, q, nl, p)
    chunk = max(1, MAX_SAMPLE_ELEMENTS // max(1, n * m * d * p))
    out = value.new_empty(n * m, d, q)
    for q0 in range(0, q, chunk):
        q1 = min(q, q0 + chunk)
        acc = None
        for lvl, v in enumerate(levels):
            sampled = F.grid_sample(
                v, grids[:, q0:q1, lvl], mode="bilinear", padding_mode="zeros", align_corners=False
            )  # (N*M, D, q, P)
            part = (sampled * wts[:, :, q0:q1, lvl]).sum(-1)
            acc = part if acc is None else acc + part
        out[:, :, q0:q1] = acc
    return out.view(n, m * d, q).transpose(1, 2)


def deform_attend(
    value: torch.Tensor,
    shapes: list[tuple[int, int]],
    ref: torch.Tensor,
    offsets: torch.Tensor,
    logits: torch.Tensor,
) -> torch.Tensor:
    """Deformable attention from its raw terms: :func:`ms_deform_attn` at the points
    ``ref + offsets / (w, h)`` weighted by ``softmax(logits)`` over each head's levels and points.

    value (N, S, M, D); ref (N, Q, R, Z, 2) in [0, 1] (x, y), with R = 1 (one reference for every
    level) or L (one per level), and Z anchors that the P points of a level take in turn (point i
    uses anchor i mod Z); offsets (N, Q, M, L, P, 2) in pixels of their level; logits
    (N, Q, M, L * P). Returns (N, Q, M * D).
    """
    n, q, m, nl, p, _ = offsets.shape
    z = ref.shape[3]
    off = offsets / _normalizer(shapes, offsets)[None, None, None, :, None]
    locs = ref[:, :, None, :, None] + off.view(n, q, m, nl, p // z, z, 2)
    weights = logits.softmax(-1).view(n, q, m, nl, p)
    return ms_deform_attn(value, shapes, locs.reshape(n, q, m, nl, p, 2), weights)


def _grid_init(offsets: nn.Linear, heads: int, levels: int, points: int) -> None:
    """Deformable DETR's initialisation: zero weights, biases fanning out per head."""
    nn.init.zeros_(offsets.weight)
    thetas = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]
    grid = grid.view(heads, 1, 1, 2).repeat(1, levels, points, 1)
    for i in range(points):
        grid[:, :, i, :] *= i + 1
    repeats = offsets.out_features // grid.numel()
    with torch.no_grad():
        offsets.bias.copy_(grid.view(heads, 1, -1).repeat(1, repeats, 1).view(-1))


def _xavier(linear: nn.Linear) -> None:
    nn.init.xavier_uniform_(linear.weight)
    nn.init.zeros_(linear.bias)


def _normalizer(shapes: list[tuple[int, int]], like: torch.Tensor) -> torch.Tensor:
    return torch.tensor([[w, h] for h, w in shapes], dtype=like.dtype, device=like.device)


class TemporalSelfAttention(nn.Module):
    """BEV queries attend to the previous BEV (aligned with the ego motion) and to themselves."""

    attend: Attend = staticmethod(deform_attend)

    def __init__(self, dims: int, heads: int, levels: int = 1, points: int = 4) -> None:
        super().__init__()
        self.dims, self.heads, self.levels, self.points, self.queue = dims, heads, levels, points, 2
        n = self.queue * heads * levels * points
        self.sampling_offsets = nn.Linear(dims * self.queue, n * 2)
        self.attention_weights = nn.Linear(dims * self.queue, n)
        self.value_proj = nn.Linear(dims, dims)
        self.output_proj = nn.Linear(dims, dims)
        self.dropout = nn.Dropout(0.1)
        _grid_init(self.sampling_offsets, heads, levels * self.queue, points)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        _xavier(self.value_proj)
        _xavier(self.output_proj)

    def forward(
        self,
        query: torch.Tensor,  # (B, Q, C)
        query_pos: torch.Tensor,  # (B, Q, C)
        value: torch.Tensor | None,  # (B*2, Q, C): [previous BEV, current query] per sample
        ref_2d: torch.Tensor,  # (B*2, Q, 1, 2)
        bev_hw: tuple[int, int],
        has_prev: torch.Tensor | None = None,  # (B,) bool: per sample, whether ``value`` holds one
    ) -> torch.Tensor:
        identity = query
        b, nq, c = query.shape
        if value is None:
            value = torch.stack([query, query], 1).reshape(b * 2, nq, c)
        elif has_prev is not None:  # per sample: the previous BEV, or the query twice (as None)
            own = query[:, None].expand(b, 2, nq, c)
            keep = has_prev.view(b, 1, 1, 1)
            value = torch.where(keep, value.view(b, 2, nq, c), own).reshape(b * 2, nq, c)
        q = query + query_pos
        q = torch.cat([value.view(b, 2, nq, c)[:, 0], q], -1)
        v = self.value_proj(value).view(b * 2, nq, self.heads, c // self.heads)
        m, lv, p = self.heads, self.levels, self.points
        off = self.sampling_offsets(q).view(b, nq, m, 2, lv, p, 2)
        off = off.permute(0, 3, 1, 2, 4, 5, 6).reshape(b * 2, nq, m, lv, p, 2)
        logits = self.attention_weights(q).view(b, nq, m, 2, lv * p)
        logits = logits.permute(0, 3, 1, 2, 4).reshape(b * 2, nq, m, lv * p)
        ref = ref_2d.view(b * 2, nq, 1, 1, 2)
        out = self.attend(v, [bev_hw], ref, off, logits).view(b, 2, nq, c).mean(1)
        return self.dropout(self.output_proj(out)) + identity


class MSDeformableAttention3D(nn.Module):
    """Deformable attention from the pillar's projected points (D anchors share the P points)."""

    attend: Attend = staticmethod(deform_attend)

    def __init__(self, dims: int, heads: int, levels: int, points: int) -> None:
        super().__init__()
        self.dims, self.heads, self.levels, self.points = dims, heads, levels, points
        self.sampling_offsets = nn.Linear(dims, heads * levels * points * 2)
        self.attention_weights = nn.Linear(dims, heads * levels * points)
        self.value_proj = nn.Linear(dims, dims)
        _grid_init(self.sampling_offsets, heads, levels, points)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        _xavier(self.value_proj)

    def forward(
        self,
        query: torch.Tensor,  # (N, Q, C)
        value: torch.Tensor,  # (N, S, C)
        ref: torch.Tensor,  # (N, Q, D, 2) normalised image coordinates
        shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        n, nq, c = query.shape
        m, lv, p = self.heads, self.levels, self.points
        za = ref.shape[2]
        if p % za:
            raise ValueError(f"{p} sampling points do not split over {za} pillar anchors")
        v = self.value_proj(value).view(n, value.shape[1], m, c // m)
        off = self.sampling_offsets(query).view(n, nq, m, lv, p, 2)
        logits = self.attention_weights(query).view(n, nq, m, lv * p)
        return self.attend(v, shapes, ref.view(n, nq, 1, za, 2), off, logits)


class SpatialCrossAttention(nn.Module):
    """Each BEV query samples the cameras its pillar projects into; averaged over those cameras.

    Like BEVFormer, only the queries that hit a camera are evaluated for it: per (sample, camera)
    the hit queries are gathered to the front (a stable sort, no Python loop), attended, and
    scattered back. With ``dense = True`` (the exported graphs: static shapes, no data-dependent
    length) every query is evaluated for every camera and the misses are masked out, which is
    the same sum (each query's attention is independent of the others'; tests pin the equality).
    """

    #: Evaluate every query for every camera and mask (static shapes) instead of gathering the hits.
    dense: bool = False

    def __init__(self, dims: int, heads: int, levels: int, points: int) -> None:
        super().__init__()
        self.deformable_attention = MSDeformableAttention3D(dims, heads, levels, points)
        self.output_proj = nn.Linear(dims, dims)
        self.dropout = nn.Dropout(0.1)
        _xavier(self.output_proj)

    def forward(
        self,
        query: torch.Tensor,  # (B, Q, C)
        value: torch.Tensor,  # (B, cams, S, C)
        ref_cam: torch.Tensor,  # (B, cams, Q, D, 2)
        bev_mask: torch.Tensor,  # (B, cams, Q, D) bool
        shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        b, nq, c = query.shape
        cams, za = value.shape[1], ref_cam.shape[3]
        hit = bev_mask.any(-1)  # (B, cams, Q)
        if self.dense:
            return self._dense(query, value, ref_cam, hit, shapes)
        max_len = max(1, int(hit.sum(-1).max()))
        order = torch.argsort((~hit).to(torch.uint8), dim=-1, stable=True)[..., :max_len]
        valid = torch.gather(hit, -1, order).unsqueeze(-1).to(query.dtype)  # (B, cams, L, 1)
        q = torch.gather(
            query[:, None].expand(b, cams, nq, c), 2, order[..., None].expand(b, cams, max_len, c)
        )
        r = torch.gather(ref_cam, 2, order[..., None, None].expand(b, cams, max_len, za, 2))
        out = self.deformable_attention(
            q.reshape(b * cams, max_len, c),
            value.reshape(b * cams, value.shape[2], c),
            r.reshape(b * cams, max_len, za, 2),
            shapes,
        ).view(b, cams, max_len, c)
        out = out * valid
        slots = query.new_zeros(b, nq, c)
        slots.scatter_add_(
            1,
            order.reshape(b, cams * max_len, 1).expand(b, cams * max_len, c),
            out.reshape(b, -1, c),
        )
        count = hit.sum(1).clamp(min=1).to(query.dtype)  # (B, Q)
        slots = slots / count[..., None]
        return self.dropout(self.output_proj(slots)) + query

    def _dense(self, query, value, ref_cam, hit, shapes):
        b, nq, c = query.shape
        cams, za = value.shape[1], ref_cam.shape[3]
        # A missed query's points may project far outside the image: park them at the centre
        # (their result is masked out) so no runtime sees extreme sampling coordinates.
        r = torch.where(hit[..., None, None], ref_cam, torch.full_like(ref_cam, 0.5))
        out = self.deformable_attention(
            query[:, None].expand(b, cams, nq, c).reshape(b * cams, nq, c),
            value.reshape(b * cams, value.shape[2], c),
            r.reshape(b * cams, nq, za, 2),
            shapes,
        ).view(b, cams, nq, c)
        slots = torch.where(hit[..., None], out, torch.zeros_like(out)).sum(1)
        count = hit.sum(1).clamp(min=1).to(query.dtype)  # (B, Q)
        slots = slots / count[..., None]
        return self.dropout(self.output_proj(slots)) + query


class CustomMSDeformableAttention(nn.Module):
    """Decoder cross-attention: object queries sample the BEV around their reference points."""

    attend: Attend = staticmethod(deform_attend)

    def __init__(self, dims: int, heads: int, levels: int = 1, points: int = 4) -> None:
        super().__init__()
        self.dims, self.heads, self.levels, self.points = dims, heads, levels, points
        self.sampling_offsets = nn.Linear(dims, heads * levels * points * 2)
        self.attention_weights = nn.Linear(dims, heads * levels * points)
        self.value_proj = nn.Linear(dims, dims)
        self.output_proj = nn.Linear(dims, dims)
        self.dropout = nn.Dropout(0.1)
        _grid_init(self.sampling_offsets, heads, levels, points)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        _xavier(self.value_proj)
        _xavier(self.output_proj)

    def forward(
        self,
        query: torch.Tensor,  # (B, Q, C)
        query_pos: torch.Tensor,
        value: torch.Tensor,  # (B, S, C)
        ref: torch.Tensor,  # (B, Q, L, 2)
        shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        identity = query
        b, nq, c = query.shape
        m, lv, p = self.heads, self.levels, self.points
        q = query + query_pos
        v = self.value_proj(value).view(b, value.shape[1], m, c // m)
        off = self.sampling_offsets(q).view(b, nq, m, lv, p, 2)
        logits = self.attention_weights(q).view(b, nq, m, lv * p)
        out = self.attend(v, shapes, ref.view(b, nq, lv, 1, 2), off, logits)
        return self.dropout(self.output_proj(out)) + identity
