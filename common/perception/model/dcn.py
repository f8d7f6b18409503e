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
    #: Run as the ``bevsplit::modulated_deform_conv2d`` operator (the exported graphs: one ONNX
    #: ``DeformConv``) instead of its ops inline; the same arithmetic either way.
    as_op: bool = False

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
        om = self.conv_offset(x)
        o1, o2, mask = om.chunk(3, dim=1)
        offset = torch.cat([o1, o2], dim=1)  # (b, 2 * k2, ho, wo): (dy, dx) per tap
        mask = mask.sigmoid()
        if self.as_op:
            return torch.ops.bevsplit.modulated_deform_conv2d(
                x, offset, mask, self.weight, self.bias, self.stride, self.padding, self.dilation
            )
        return deform_conv(
            x, offset, mask, self.weight, self.bias, self.stride, self.padding, self.dilation
        )


def deform_conv(
    x: torch.Tensor,
    offset: torch.Tensor,  # (b, 2 * k * k, ho, wo): the (dy, dx) of each tap
    mask: torch.Tensor,  # (b, k * k, ho, wo): each tap's modulation (after the sigmoid)
    weight: torch.Tensor,  # (out, in, k, k)
    bias: torch.Tensor | None,
    stride: int,
    padding: int,
    dilation: int,
) -> torch.Tensor:
    """The modulated deformable convolution of ``x`` (one group, one deform group)."""
    b, c, h, w = x.shape
    out_channels, k = weight.shape[0], weight.shape[-1]
    k2 = k * k
    s, p, d = stride, padding, dilation
    ho, wo = offset.shape[-2:]
    offset = offset.view(b, k2, 2, ho, wo)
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
    return F.conv2d(
        cols.reshape(b, c * k2, ho, wo), weight.reshape(out_channels, c * k2, 1, 1), bias
    )


@torch.library.custom_op("bevsplit::modulated_deform_conv2d", mutates_args=())
def _deform_conv_op(
    x: torch.Tensor,
    offset: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int,
    padding: int,
    dilation: int,
) -> torch.Tensor:
    """:func:`deform_conv` as one operator, so an exporter can map it to ONNX's ``DeformConv``
    (:mod:`common.compute.export`); the same arithmetic when it runs in torch."""
    return deform_conv(x, offset, mask, weight, bias, stride, padding, dilation)


@_deform_conv_op.register_fake
def _(x, offset, mask, weight, bias, stride, padding, dilation):
    ho, wo = offset.shape[-2:]
    return x.new_empty(x.shape[0], weight.shape[0], ho, wo)
