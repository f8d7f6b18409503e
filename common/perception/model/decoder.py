"""DETR-style decoder on the BEV with iterative reference-point refinement (BEVFormer's
``DetectionTransformerDecoder`` with ``DetrTransformerDecoderLayer`` layers)."""

from __future__ import annotations

import torch
from torch import nn

from common.perception.model.attention import CustomMSDeformableAttention
from common.perception.model.encoder import FFN


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class MultiheadAttention(nn.Module):
    """mmcv's wrapper: ``attn`` is a torch MultiheadAttention; q = k = x + pos, v = x."""

    def __init__(self, dims: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dims, heads, dropout=0.1, batch_first=True)
        self.proj_drop = nn.Dropout(0.0)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        qk = x + pos
        out = self.attn(qk, qk, x, need_weights=False)[0]
        return x + self.proj_drop(out)


class DecoderLayer(nn.Module):
    def __init__(self, dims: int, heads: int, ffn: int, points: int) -> None:
        super().__init__()
        self.attentions = nn.ModuleList(
            [MultiheadAttention(dims, heads), CustomMSDeformableAttention(dims, heads, 1, points)]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(dims, ffn)])

    def forward(self, query, query_pos, bev, ref, bev_hw):
        q = self.norms[0](self.attentions[0](query, query_pos))
        q = self.norms[1](self.attentions[1](q, query_pos, bev, ref, [bev_hw]))
        return self.norms[2](self.ffns[0](q))


class DetectionTransformerDecoder(nn.Module):
    def __init__(self, cfg) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(cfg.embed_dims, cfg.num_heads, cfg.ffn_dims, cfg.decoder_points)
            for _ in range(cfg.decoder_layers)
        )

    def forward(self, query, query_pos, bev, reference, reg_branches, bev_hw):
        """Returns the last layer's output, its input reference points and its regression."""
        out, ref_in, reg = query, reference, None
        for lid, layer in enumerate(self.layers):
            ref_in = reference
            out = layer(out, query_pos, bev, reference[..., :2].unsqueeze(2), bev_hw)
            reg = reg_branches[lid](out)
            new_ref = torch.cat(
                [
                    reg[..., 0:2] + inverse_sigmoid(reference[..., 0:2]),
                    reg[..., 4:5] + inverse_sigmoid(reference[..., 2:3]),
                ],
                -1,
            )
            reference = new_ref.sigmoid()
        return out, ref_in, reg
