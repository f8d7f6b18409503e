"""The optimiser and its learning-rate schedule, as ``bevformer_tiny.py`` sets them.

- AdamW, lr 2e-4, weight decay 0.01 on every trainable parameter (mmcv's default
  ``paramwise_cfg`` decays biases and norms too); the backbone's parameters form their own group
  with an lr multiplier (upstream 0.1, for its ImageNet-pretrained backbone; from random
  initialisation the backbone must learn as fast as the rest, so the default here is 1.0).
- Linear warm-up over the first 500 iterations from 1/3 of the scheduled lr, and cosine annealing
  to 1e-3 of the base lr (mmcv's ``CosineAnnealingLrUpdaterHook`` with ``warmup='linear'``,
  ``warmup_ratio=1/3``, ``min_lr_ratio=1e-3``), counted in iterations over the whole run (upstream
  anneals by epoch; a run here is a number of steps).
- Gradients clipped to an L2 norm of 35 (``grad_clip=dict(max_norm=35, norm_type=2)``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import nn

LR = 2e-4
WEIGHT_DECAY = 0.01
WARMUP_ITERS = 500
WARMUP_RATIO = 1.0 / 3
MIN_LR_RATIO = 1e-3
GRAD_CLIP = 35.0
BACKBONE_PREFIX = "img_backbone."


@dataclass(frozen=True)
class Schedule:
    """The learning rate at each iteration (0-based: the iterations already done)."""

    base_lr: float = LR
    total: int = 1
    warmup_iters: int = WARMUP_ITERS
    warmup_ratio: float = WARMUP_RATIO
    min_lr_ratio: float = MIN_LR_RATIO

    def cosine(self, step: int) -> float:
        end = self.base_lr * self.min_lr_ratio
        return end + 0.5 * (self.base_lr - end) * (math.cos(math.pi * step / self.total) + 1)

    def lr(self, step: int) -> float:
        regular = self.cosine(step)
        if step >= self.warmup_iters:
            return regular
        k = (1 - step / self.warmup_iters) * (1 - self.warmup_ratio)
        return regular * (1 - k)


def param_groups(model: nn.Module, extra: Iterable[nn.Parameter], backbone_lr_mult: float):
    """The backbone's trainable parameters (with ``lr_mult``) and all the others."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith(BACKBONE_PREFIX) else rest).append(p)
    rest += [p for p in extra if p.requires_grad]
    return [
        {"params": backbone, "lr_mult": float(backbone_lr_mult), "name": "backbone"},
        {"params": rest, "lr_mult": 1.0, "name": "rest"},
    ]


def build_optimizer(model, extra=(), *, lr: float = LR, weight_decay: float = WEIGHT_DECAY,
                    backbone_lr_mult: float = 1.0) -> torch.optim.AdamW:  # fmt: skip
    # foreach: one multi-tensor update instead of a Python loop over the ~1,500 parameters
    return torch.optim.AdamW(
        param_groups(model, extra, backbone_lr_mult), lr=lr, weight_decay=weight_decay,
        foreach=True,
    )  # fmt: skip


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Every group at ``lr`` times its multiplier."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_mult", 1.0)
