"""What travels from the vehicle to the cloud after the split, and the precision policy.

Precision on this CPU build (torch 2.13.0+cpu), measured, not assumed:

- ``fp32``: computes in float32, outputs float32.
- ``fp16``: computes in float16 (CPU float16 convolutions, BatchNorm and ``grid_sample`` run
  natively in torch 2.13), outputs float16. DCNv2 computes its sampling positions and samples in
  float32 and casts the sampled columns back (see :mod:`common.perception.model.dcn`).
- ``fp8``: there are no float8 convolutions on CPU, so it computes in bfloat16 (DCNv2 sampling
  again in float32) and outputs ``torch.float8_e4m3fn`` with one per-tensor scale:
  ``stored = round(x / scale)`` with ``scale = max|x| / 448`` (448 is e4m3fn's largest finite
  value); the real value is ``stored.float() * scale``.

On a device with native support the same policy table is the place to change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from common.adaptation.keys import PRECISIONS, Precision
from common.perception.model.errors import ModelInputError

FP8_MAX = 448.0


@dataclass(frozen=True)
class PrecisionPolicy:
    name: Precision
    compute: torch.dtype
    output: torch.dtype


POLICIES: dict[Precision, PrecisionPolicy] = {
    "fp32": PrecisionPolicy("fp32", torch.float32, torch.float32),
    "fp16": PrecisionPolicy("fp16", torch.float16, torch.float16),
    "fp8": PrecisionPolicy("fp8", torch.bfloat16, torch.float8_e4m3fn),
}


def policy(precision: str) -> PrecisionPolicy:
    if precision not in POLICIES:
        raise ModelInputError(
            f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}"
        )
    return POLICIES[precision]


@dataclass
class SplitFeatures:
    """The activation after block ``split`` (key ``"x"``) first, then the earlier stage outputs the
    neck still needs (``"c3"``, ``"c4"``), each (6, C, h, w) or (B, 6, C, h, w)."""

    split: int
    precision: Precision
    tensors: dict[str, torch.Tensor]
    scales: dict[str, float] = field(default_factory=dict)

    def num_elements(self) -> int:
        return sum(t.numel() for t in self.tensors.values())

    def num_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors.values())


def quantize(x: torch.Tensor, p: PrecisionPolicy) -> tuple[torch.Tensor, float]:
    if p.output == torch.float8_e4m3fn:
        amax = float(x.detach().abs().max().float()) if x.numel() else 0.0
        scale = amax / FP8_MAX if amax > 0 and amax == amax else 1.0
        return (x.float() / scale).clamp(-FP8_MAX, FP8_MAX).to(torch.float8_e4m3fn), scale
    return x.to(p.output), 1.0


def dequantize(t: torch.Tensor, scale: float, dtype: torch.dtype) -> torch.Tensor:
    if not t.is_floating_point():
        raise ModelInputError(f"split feature has dtype {t.dtype}, expected a float dtype")
    if scale != 1.0 or t.dtype in (torch.float8_e4m3fn, torch.float8_e5m2):
        return (t.float() * scale).to(dtype)
    return t.to(dtype)
