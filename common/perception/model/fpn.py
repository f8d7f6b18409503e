"""Feature pyramid network with mmdet's options as BEVFormer configures them.

``lateral_convs[i]`` (1x1) and ``fpn_convs[i]`` (3x3) per input level, top-down nearest upsampling,
and ``num_outs - len(in_channels)`` extra 3x3/2 convolutions on the last output
(``add_extra_convs='on_output'``), with a ReLU before every extra convolution after the first
(``relu_before_extra_convs=True``). Each convolution sits in a ``.conv`` attribute as in mmcv's
``ConvModule`` so the checkpoint keys (``img_neck.lateral_convs.0.conv.weight``...) match.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvModule(nn.Module):
    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, padding: int = 0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=padding, bias=True)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class FPN(nn.Module):
    def __init__(self, in_channels: list[int], out_channels: int, num_outs: int) -> None:
        super().__init__()
        if num_outs < len(in_channels):
            raise ValueError("num_outs must be at least the number of input levels")
        self.num_ins, self.num_outs = len(in_channels), num_outs
        self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in in_channels)
        convs = [ConvModule(out_channels, out_channels, 3, padding=1) for _ in in_channels]
        convs += [
            ConvModule(out_channels, out_channels, 3, stride=2, padding=1)
            for _ in range(num_outs - self.num_ins)
        ]
        self.fpn_convs = nn.ModuleList(convs)

    def forward(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs, strict=True)]
        for i in range(self.num_ins - 1, 0, -1):
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        outs = [self.fpn_convs[i](laterals[i]) for i in range(self.num_ins)]
        for i in range(self.num_ins, self.num_outs):
            src = outs[-1] if i == self.num_ins else F.relu(outs[-1])
            outs.append(self.fpn_convs[i](src))
        return outs
