"""Photometric jitter of the camera images, in the spirit of BEVFormer's training pipeline.

Upstream's ``PhotoMetricDistortionMultiViewImage`` draws, per camera, a brightness shift
(+-32), a contrast factor (0.5..1.5), a saturation factor (0.5..1.5), a hue shift and a channel
swap, on the 0..255 image before normalisation. Here: brightness, contrast and saturation with
the same ranges, each applied with probability 1/2, per camera, on the image recovered from the
normalised network input (the padding stays zero); no hue shift (it needs an HSV round trip, and
the rendered world's colours are what identifies a class) and no channel swap. Everything is drawn
from the given ``numpy`` generator, so a step's augmentation is a function of its seed.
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
