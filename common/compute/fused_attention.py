"""The fused multi-scale deformable attention kernel: ``kernels/ms_deform_attn.cpp``, built with
``torch.utils.cpp_extension`` on first use (for this CPU: see :func:`_build_flags`) and cached by
torch (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``; rebuilt when the source or
torch changes).

The pure-torch reference (:func:`common.perception.model.attention.deform_attend`) places the
points, takes the softmax of the logits, samples each level with ``grid_sample`` into a tensor of
every (head, channel, query, point) sample, then weights and sums it: on nano's cloud part that
tensor and the passes over it were about 40 % of the time. The kernel computes the same sum without
that tensor (the softmax and the point placement included: per query and head, first the weights
and every point's coordinates in vectorised loops, then the four bilinear corners of each point,
gathered from the value in its own layout); it is the same function
(bilinear, zeros outside, ``align_corners=False``), equal to the reference within float32
rounding (the order of the sum differs). It runs float32 on the CPU, in parallel over queries with
torch's intra-op threads; other dtypes and devices use the reference.

Building needs a C++ compiler and ninja (``torch.utils.cpp_extension``'s requirements); where the
build fails, :func:`fused_attend` says why and the engine keeps the reference.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import torch

from common.perception.model.attention import Attend, deform_attend

SOURCE = Path(__file__).with_name("kernels") / "ms_deform_attn.cpp"
_EXTENSION = "bevsplit_ms_deform_attn"
_built: dict[str, Any] = {}


class KernelUnavailable(RuntimeError):
    """The fused kernel could not be built here (the message says why)."""


def _build_flags() -> tuple[str, list[str]]:
    """The extension's name and compiler flags: built for this CPU (``-march=native``: about a
    quarter faster here than the baseline x86-64 instructions) under a name that carries a hash
    of the CPU's feature flags, so a cache shared between different machines never loads a build
    for another CPU; the baseline build where the flags are unknown."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        text = ""
    features = next((line for line in text.splitlines() if line.startswith("flags")), "")
    if not features:
        return _EXTENSION, ["-O3"]
    tag = hashlib.sha256(features.encode()).hexdigest()[:10]
    return f"{_EXTENSION}_{tag}", ["-O3", "-march=native", "-fno-math-errno"]


def missing_toolchain() -> str | None:
    """What building the kernel lacks here (None: a C++ compiler and ninja are found). The ninja
    of the ``ninja`` package beside this interpreter counts (its folder goes on ``PATH``, where
    torch looks for it)."""
    here = Path(sys.executable).parent
    if shutil.which("ninja") is None and (here / "ninja").is_file():
        os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"
    if shutil.which("ninja") is None:
        return "ninja is not installed (pip install ninja)"
    if not any(shutil.which(c) for c in (os.environ.get("CXX", "c++"), "c++", "g++")):
        return "no C++ compiler (c++, g++ or $CXX)"
    return None


def _extension():
    if "ext" in _built:
        return _built["ext"]
    if "error" in _built:
        raise KernelUnavailable(_built["error"])
    from torch.utils import cpp_extension  # lazy: imports setuptools, only needed to build

    missing = missing_toolchain()
    if missing:
        _built["error"] = f"cannot build {SOURCE.name}: {missing}"
        raise KernelUnavailable(_built["error"])
    try:
        name, flags = _build_flags()
        ext = cpp_extension.load(name, [str(SOURCE)], extra_cflags=flags, verbose=False)
    except (RuntimeError, OSError, ImportError) as e:  # torch wraps a failed build in these
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        _built["error"] = f"building {SOURCE.name} failed: {first[:200]}"
        raise KernelUnavailable(_built["error"]) from e
    _built["ext"] = ext
    return ext


def fused_attend() -> Attend:
    """The fused kernel as an :data:`Attend` (``KernelUnavailable`` if it cannot be built)."""
    ext = _extension()
    shapes_cache: dict[tuple[tuple[int, int], ...], torch.Tensor] = {}

    def attend(value, shapes, ref, offsets, logits):
        terms = (value, ref, offsets, logits)
        if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in terms):
            return deform_attend(value, shapes, ref, offsets, logits)
        key = tuple((int(h), int(w)) for h, w in shapes)
        if key not in shapes_cache:
            shapes_cache[key] = torch.tensor(key, dtype=torch.int64).view(len(key), 2)
        return ext.forward(value, shapes_cache[key], ref, offsets, logits)

    return attend


def install(model: torch.nn.Module, attend: Attend) -> int:
    """Set ``attend`` on every deformable attention module of ``model``; how many."""
    n = 0
    for module in model.modules():
        if hasattr(type(module), "attend"):
            module.attend = attend
            n += 1
    return n


def install_fused(model: torch.nn.Module, who: str) -> str:
    """Install the fused kernel on ``model``'s attention modules: ``"on"``, or ``"unavailable"``
    after one line on stderr naming ``who`` (the engine) and why (the reference stays)."""
    try:
        install(model, fused_attend())
    except KernelUnavailable as e:
        print(f"{who}: the fused attention kernel is unavailable ({e}); the BEV head uses the "
              "reference attention", file=sys.stderr)  # fmt: skip
        return "unavailable"
    return "on"
