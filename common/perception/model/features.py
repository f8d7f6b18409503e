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

On a CUDA device (:func:`policy` with ``device``): ``fp32`` and ``fp16`` compute as above;
``fp8`` computes in float16, or in ``float8_e4m3fn`` itself where this torch and GPU run the
backbone's operations in it (:func:`fp8_computes_natively` tries them once per device); either
way it is sent as e4m3 with its scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import torch
import torch.nn.functional as F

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


def policy(precision: str, device: torch.device | str | None = None) -> PrecisionPolicy:
    """What ``precision`` computes in and sends, on ``device`` (None: the CPU)."""
    if precision not in POLICIES:
        raise ModelInputError(
            f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}"
        )
    p = POLICIES[precision]
    if device is None or torch.device(device).type != "cuda" or p.name != "fp8":
        return p
    native = fp8_computes_natively(str(torch.device(device)))
    return PrecisionPolicy("fp8", torch.float8_e4m3fn if native else torch.float16, p.output)


@lru_cache(maxsize=8)
def fp8_computes_natively(device: str) -> bool:
    """Whether a convolution, a multiplication, an addition, ReLU and max-pooling run in
    ``float8_e4m3fn`` on ``device`` (tried once on a tiny tensor; torch 2.13 has no float8
    convolution)."""
    try:
        x = torch.ones(1, 2, 4, 4, device=device).to(torch.float8_e4m3fn)
        w = torch.ones(2, 2, 3, 3, device=device).to(torch.float8_e4m3fn)
        y = F.max_pool2d(F.relu(F.conv2d(x, w, padding=1) * x + x), 2)
    except (RuntimeError, NotImplementedError, TypeError, AssertionError):
        return False  # AssertionError: a CPU build of torch asked for a CUDA tensor
    return y.dtype == torch.float8_e4m3fn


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


def all_finite(t: torch.Tensor) -> bool:
    """Whether every element of ``t`` is finite. The minimum and maximum propagate NaN and show
    +-inf, so both finite <=> all finite: one reduction and no temporary as large as ``t`` (which
    ``isfinite(t).all()`` allocates, at about 25x the time on a split tensor)."""
    if t.numel() == 0:
        return True
    lo, hi = torch.aminmax(t)
    return bool(torch.isfinite(lo) and torch.isfinite(hi))


def dequantize(t: torch.Tensor, scale: float, dtype: torch.dtype) -> torch.Tensor:
    if not t.is_floating_point():
        raise ModelInputError(f"split feature has dtype {t.dtype}, expected a float dtype")
    if scale != 1.0 or t.dtype in (torch.float8_e4m3fn, torch.float8_e5m2):
        return (t.float() * scale).to(dtype)
    return t.to(dtype)
