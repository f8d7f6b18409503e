"""The fused multi-scale deformable attention kernel: ``kernels/ms_deform_attn.cpp``, built with
``torch.utils.cpp_extension`` on first use and cached by torch (``TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``; rebuilt when the source or torch changes).

The pure-torch reference (:func:`common.perception.model.attention.ms_deform_attn`) samples each
level with ``grid_sample`` into a tensor of every (head, channel, query, point) sample, then weights
and sums it: on nano's cloud part that tensor and the two passes over it were about 40 % of the
time. The kernel computes the same sum in one pass over the sampling points, gathering the four
bilinear corners of each point from the value in its own layout; it is the same function
(bilinear, zeros outside, ``align_corners=False``), equal to the reference within float32
rounding (the order of the sum differs). It runs float32 on the CPU, in parallel over queries with
torch's intra-op threads; other dtypes and devices use the reference.

Building needs a C++ compiler and ninja (``torch.utils.cpp_extension``'s requirements); where the
build fails, :func:`fused_sampler` says why and the engine keeps the reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from common.perception.model.attention import Sampler, ms_deform_attn

SOURCE = Path(__file__).with_name("kernels") / "ms_deform_attn.cpp"
_EXTENSION = "bevsplit_ms_deform_attn"
_built: dict[str, Any] = {}


class KernelUnavailable(RuntimeError):
    """The fused kernel could not be built here (the message says why)."""


def _extension():
    if "ext" in _built:
        return _built["ext"]
    if "error" in _built:
        raise KernelUnavailable(_built["error"])
    from torch.utils import cpp_extension  # lazy: imports setuptools, only needed to build

    try:
        ext = cpp_extension.load(_EXTENSION, [str(SOURCE)], extra_cflags=["-O3"], verbose=False)
    except (RuntimeError, OSError, ImportError) as e:  # torch wraps a failed build in these
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        _built["error"] = f"building {SOURCE.name} failed: {first[:200]}"
        raise KernelUnavailable(_built["error"]) from e
    _built["ext"] = ext
    return ext


def fused_sampler() -> Sampler:
    """The fused kernel as a :data:`Sampler` (``KernelUnavailable`` if it cannot be built)."""
    ext = _extension()
    shapes_cache: dict[tuple[tuple[int, int], ...], torch.Tensor] = {}

    def sample(value, shapes, locations, weights):
        if not (value.dtype == locations.dtype == weights.dtype == torch.float32) or (
            value.device.type != "cpu"
        ):
            return ms_deform_attn(value, shapes, locations, weights)
        key = tuple((int(h), int(w)) for h, w in shapes)
        if key not in shapes_cache:
            shapes_cache[key] = torch.tensor(key, dtype=torch.int64).view(len(key), 2)
        return ext.forward(value, shapes_cache[key], locations, weights)

    return sample


def install(model: torch.nn.Module, sampler: Sampler) -> int:
    """Set ``sampler`` on every deformable attention module of ``model``; how many."""
    n = 0
    for module in model.modules():
        if hasattr(type(module), "sampler"):
            module.sampler = sampler
            n += 1
    return n
