"""DETR-style decoder on the BEV with iterative reference-point refinement (BEVFormer's
``DetectionTransformerDecoder`` with ``DetrTransformerDecoderLayer`` layers).

For training, :meth:`DetectionTransformerDecoder.layers_out` gives every layer's output (upstream's
``return_intermediate=True``), and ``groups`` > 1 splits the queries into that many equal groups
that attend only among themselves in the self-attention (Group DETR; BEVFormer v2's
``GroupMultiheadAttention``). Each layer's refined reference points are detached before the next
layer, as upstream does; at inference that changes no value."""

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

    def forward(self, x: torch.Tensor, pos: torch.Tensor, groups: int = 1) -> torch.Tensor:
        if groups > 1:
            return self._grouped(x, pos, groups)
        qk = x + pos
        out = self.attn(qk, qk, x, need_weights=False)[0]
        return x + self.proj_drop(out)

    def _grouped(self, x: torch.Tensor, pos: torch.Tensor, groups: int) -> torch.Tensor:
        """Self-attention within each of ``groups`` equal slices of the queries: the groups
        become batch entries, (B, G*Q, C) -> (B*G, Q, C), and back."""
        b, n, c = x.shape
        if n % groups:
            raise ValueError(f"{n} queries do not split into {groups} equal groups")
        xg = x.reshape(b * groups, n // groups, c)
        qk = xg + pos.reshape(b * groups, n // groups, c)
        out = self.attn(qk, qk, xg, need_weights=False)[0].reshape(b, n, c)
        return x + self.proj_drop(out)


class DecoderLayer(nn.Module):
    def __init__(self, dims: int, heads: int, ffn: int, points: int) -> None:
        super().__init__()
        self.attentions = nn.ModuleList(
            [MultiheadAttention(dims, heads), CustomMSDeformableAttention(dims, heads, 1, points)]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(dims, ffn)])

    def forward(self, query, query_pos, bev, ref, bev_hw, groups: int = 1):
        q = self.norms[0](self.attentions[0](query, query_pos, groups))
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
        return self.layers_out(query, query_pos, bev, reference, reg_branches, bev_hw)[-1]

    def layers_out(self, query, query_pos, bev, reference, reg_branches, bev_hw, groups: int = 1):
        """Per layer: (output, its input reference points, its regression)."""
        out, outs = query, []
        for lid, layer in enumerate(self.layers):
            ref_in = reference
            out = layer(out, query_pos, bev, reference[..., :2].unsqueeze(2), bev_hw, groups)
            reg = reg_branches[lid](out)
            outs.append((out, ref_in, reg))
            new_ref = torch.cat(
                [
                    reg[..., 0:2] + inverse_sigmoid(reference[..., 0:2]),
                    reg[..., 4:5] + inverse_sigmoid(reference[..., 2:3]),
                ],
                -1,
            )
            reference = new_ref.sigmoid().detach()
        return outs
