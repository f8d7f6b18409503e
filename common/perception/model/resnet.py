"""Bottleneck ResNet-50/101 backbone with frozen BatchNorm and optional DCNv2, split-friendly.

Written the way torchvision's ``resnet.py`` reads (a ``Bottleneck`` block and a ``_make_layer``);
the parameter names follow mmdet's ResNet (``conv1``/``bn1``/``layer1``... ``downsample.0/1``), which
is what BEVFormer's ``img_backbone.*`` checkpoint keys use. ``style="caffe"`` puts a stage's stride
in the first 1x1 convolution (base, small), ``"pytorch"`` in the 3x3 one (tiny).

:meth:`ResNet.units` is the ordered sequence ``[stem, block 1, ..., block n]``: running the backbone
up to split ``k`` is ``units[: k + 1]``, finishing it is ``units[k + 1 :]``.
"""

from __future__ import annotations

import torch
from torch import nn

from common.perception.model.configs import ModelConfig
from common.perception.model.dcn import ModulatedDeformConv2d


class FrozenBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm whose statistics and affine parameters never change (BEVFormer: norm_eval),
    until :meth:`unfreeze`: training from random initialisation needs them to learn
    (``norm_eval=False``, ``requires_grad=True``); the trained values stay plain BN state."""

    def __init__(self, num_features: int) -> None:
        super().__init__(num_features)
        self.frozen = True
        for p in self.parameters():
            p.requires_grad_(False)

    def unfreeze(self) -> FrozenBatchNorm2d:
        self.frozen = False
        for p in self.parameters():
            p.requires_grad_(True)
        return self

    def train(self, mode: bool = True) -> FrozenBatchNorm2d:
        return super().train(mode and not self.frozen)


class Stem(nn.Module):
    """7x7/2 convolution, BN, ReLU, 3x3/2 max-pool (stride 4 in total)."""

    def __init__(self, conv1: nn.Conv2d, bn1: nn.BatchNorm2d) -> None:
        super().__init__()
        # Held by reference: the parameters are registered on the ResNet (mmdet's key names).
        self._parts = (conv1, bn1)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv1, bn1 = self._parts
        return self.maxpool(self.relu(bn1(conv1(x))))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(
        self,
        inplanes: int,
        planes: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        style: str = "pytorch",
        dcn: bool = False,
    ) -> None:
        super().__init__()
        s1, s2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, stride=s1, bias=False)
        self.bn1 = FrozenBatchNorm2d(planes)
        if dcn:
            self.conv2 = ModulatedDeformConv2d(planes, planes, 3, stride=s2, padding=1)
        else:
            self.conv2 = nn.Conv2d(planes, planes, 3, stride=s2, padding=1, bias=False)
        self.bn2 = FrozenBatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = FrozenBatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.style = cfg.style
        self.inplanes = cfg.base_width
        self.conv1 = nn.Conv2d(3, self.inplanes, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(self.inplanes)
        self.stem = Stem(self.conv1, self.bn1)
        for i, blocks in enumerate(cfg.stage_blocks):
            layer = self._make_layer(
                cfg.base_width * 2**i, blocks, stride=1 if i == 0 else 2, dcn=cfg.stage_with_dcn[i]
            )
            self.add_module(f"layer{i + 1}", layer)
        self._init_weights()

    def _make_layer(self, planes: int, blocks: int, stride: int, dcn: bool) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * Bottleneck.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(
                    self.inplanes, planes * Bottleneck.expansion, 1, stride=stride, bias=False
                ),
                FrozenBatchNorm2d(planes * Bottleneck.expansion),
            )
        layers = [Bottleneck(self.inplanes, planes, stride, downsample, self.style, dcn)]
        self.inplanes = planes * Bottleneck.expansion
        layers += [
            Bottleneck(self.inplanes, planes, style=self.style, dcn=dcn) for _ in range(1, blocks)
        ]
        return nn.Sequential(*layers)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():
            if isinstance(m, ModulatedDeformConv2d):  # zero offsets, as mmcv initialises them
                nn.init.zeros_(m.conv_offset.weight)
                nn.init.zeros_(m.conv_offset.bias)
            if isinstance(m, Bottleneck):
                # Random weights: damp each residual branch so activations stay O(1) over 33 blocks
                nn.init.constant_(m.bn3.weight, 0.2)

    def unfreeze_norms(self) -> None:
        """Let every BatchNorm learn in train mode (see :class:`FrozenBatchNorm2d`)."""
        for m in self.modules():
            if isinstance(m, FrozenBatchNorm2d):
                m.unfreeze()

    def units(self) -> list[nn.Module]:
        """``[stem, block 1, ..., block n]``; a split after block k is ``units[: k + 1]``."""
        blocks: list[nn.Module] = []
        i = 1
        while hasattr(self, f"layer{i}"):
            blocks.extend(getattr(self, f"layer{i}"))
            i += 1
        return [self.stem, *blocks]
