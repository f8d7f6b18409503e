"""Augmentation of the camera images: photometric jitter and GridMask.

Upstream's ``PhotoMetricDistortionMultiViewImage`` draws, per camera, a brightness shift
(+-32), a contrast factor (0.5..1.5), a saturation factor (0.5..1.5), a hue shift and a channel
swap, on the 0..255 image before normalisation. Here: brightness, contrast and saturation with
the same ranges, each applied with probability 1/2, per camera, on the image recovered from the
normalised network input (the padding stays zero); no hue shift (it needs an HSV round trip, and
the rendered world's colours are what identifies a class) and no channel swap.

:func:`grid_mask` is BEVFormer's ``GridMask(True, True, rotate=1, offset=False, ratio=0.5, mode=1,
prob=0.7)`` (``use_grid_mask=True`` in every official config): with probability 0.7, one grid of
square holes (period ``d`` drawn from 2..H-1 pixels, holes of about ``d/2``, a random phase) zeroes
a quarter of every camera's normalised input; upstream applies it to the current frame only (the
queue's frames run in eval mode, where it is off).

Everything is drawn from the given ``numpy`` generator, so a step's augmentation is a function of
its seed.
"""

from __future__ import annotations

import numpy as np
import torch

BRIGHTNESS = 32.0
CONTRAST = (0.5, 1.5)
SATURATION = (0.5, 1.5)


def photometric_jitter(
    images: torch.Tensor, norm: tuple, original_size: tuple[int, int], rng: np.random.Generator
) -> torch.Tensor:
    """(N, 3, H, W) normalised images -> jittered copies (same normalisation and padding)."""
    mean, std, _ = norm
    m = torch.tensor(mean, dtype=images.dtype).view(3, 1, 1)
    s = torch.tensor(std, dtype=images.dtype).view(3, 1, 1)
    h, w = original_size
    out = images.clone()
    for i in range(images.shape[0]):
        raw = out[i, :, :h, :w] * s + m  # 0..255, in the configuration's channel order
        if rng.random() < 0.5:
            raw = raw + float(rng.uniform(-BRIGHTNESS, BRIGHTNESS))
        if rng.random() < 0.5:
            raw = raw * float(rng.uniform(*CONTRAST))
        if rng.random() < 0.5:
            grey = raw.mean(0, keepdim=True)
            raw = grey + (raw - grey) * float(rng.uniform(*SATURATION))
        out[i, :, :h, :w] = (raw.clamp(0.0, 255.0) - m) / s
    return out


GRID_PROB = 0.7
GRID_RATIO = 0.5


def grid_mask(
    images: torch.Tensor, rng: np.random.Generator, prob: float = GRID_PROB,
    ratio: float = GRID_RATIO,
) -> torch.Tensor:  # fmt: skip
    """(N, 3, H, W) normalised images -> the same with one grid of holes zeroed (module doc)."""
    if rng.random() > prob:
        return images
    h, w = images.shape[-2:]
    hh, ww = int(1.5 * h), int(1.5 * w)
    d = int(rng.integers(2, h))
    hole = min(max(int(d * ratio + 0.5), 1), d - 1)
    st_h, st_w = int(rng.integers(d)), int(rng.integers(d))
    stripes = np.zeros((hh, ww), bool)  # upstream's mask before mode 1 inverts it
    for i in range(hh // d):
        stripes[d * i + st_h : min(d * i + st_h + hole, hh), :] = True
    for i in range(ww // d):
        stripes[:, d * i + st_w : min(d * i + st_w + hole, ww)] = True
    keep = stripes[(hh - h) // 2 : (hh - h) // 2 + h, (ww - w) // 2 : (ww - w) // 2 + w]
    return images * torch.from_numpy(keep).to(images.dtype)
