"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) in plain torch.

Same parameters as mmcv's ``ModulatedDeformConv2dPack`` (``weight``, optional ``bias``, and the
``conv_offset`` convolution that predicts 3 * 9 channels per deform group: the first two thirds are
the (dy, dx) offset pairs of the nine kernel taps, the last third the modulation mask before its
sigmoid). The input is sampled bilinearly at every tap's displaced position (zero outside the image,
as mmcv does), scaled by the mask, and the result is contracted with the weight in one 1x1
convolution. Only ``groups == deform_groups == 1`` is supported, which is what BEVFormer uses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ModulatedDeformConv2d(nn.Module):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        padding: int = 1,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.padding, self.dilation = (
            kernel_size,
            stride,
            padding,
            dilation,
        )
        k2 = kernel_size * kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        if bias:
            self.bias = nn.Parameter(torch.zeros(out_channels))
        else:
            self.register_parameter("bias", None)
        self.conv_offset = nn.Conv2d(
            in_channels, 3 * k2, kernel_size, stride=stride, padding=padding, dilation=dilation
        )
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)
        # Start as a plain convolution: zero offsets, mask sigmoid(0) = 0.5 (mmcv's init).
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        k, s, p, d = self.kernel_size, self.stride, self.padding, self.dilation
        k2 = k * k
        om = self.conv_offset(x)
        ho, wo = om.shape[-2:]
        o1, o2, mask = om.chunk(3, dim=1)
        offset = torch.cat([o1, o2], dim=1).view(b, k2, 2, ho, wo)
        mask = mask.sigmoid()
        # Tap positions on the input (pixel centres at integer coordinates), (k2, ho, wo). They are
        # computed and sampled in float32 even for float16/bfloat16 input: in those formats a
        # normalised grid coordinate has 11 or 8 significant bits, up to a pixel off on base's
        # 400-pixel-wide maps. The sampled columns go back to the compute dtype.
        dt = torch.float32
        xs = x if x.dtype == dt else x.to(dt)
        off32 = offset.to(dt)
        ky = torch.arange(k, device=x.device, dtype=dt).repeat_interleave(k) * d
        kx = torch.arange(k, device=x.device, dtype=dt).repeat(k) * d
        oy = torch.arange(ho, device=x.device, dtype=dt) * s - p
        ox = torch.arange(wo, device=x.device, dtype=dt) * s - p
        py = ky[:, None, None] + oy[None, :, None] + off32[:, :, 0]  # (b, k2, ho, wo)
        px = kx[:, None, None] + ox[None, None, :] + off32[:, :, 1]
        # align_corners=False: pixel i spans [i, i+1) in grid units, its centre is i + 0.5
        grid = torch.stack([(px + 0.5) * (2.0 / w) - 1.0, (py + 0.5) * (2.0 / h) - 1.0], dim=-1)
        cols = F.grid_sample(
            xs,
            grid.view(b, k2 * ho, wo, 2),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        ).view(b, c, k2, ho, wo)
        cols = cols.to(x.dtype)
        cols = cols * mask.unsqueeze(1)
        # The contraction over (channel, tap) as a 1x1 convolution: the columns' channel-major,
        # tap-minor order is the weight's (out, in, kh, kw) order flattened.
        weight = self.weight.reshape(self.out_channels, c * k2, 1, 1)
        return F.conv2d(cols.reshape(b, c * k2, ho, wo), weight, self.bias)
