"""The engines that run the model's parts on another runtime, by name.

:func:`parts_model` wraps a BEVFormer for the ``onnx`` engine
(:class:`~common.compute.onnx_engine.OnnxParts`) or the ``torch-compiled`` engine
(:class:`~common.compute.compiled.CompiledParts`); the torch engines' classes then run it as they
run the model (:mod:`common.compute.torch_engine`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common.compute.compiled import CompiledParts
from common.compute.onnx_engine import OnnxParts
from common.compute.parts import PartsModel

#: The engines that run on a parts runtime.
PARTS_ENGINES = ("onnx", "torch-compiled")


def parts_model(
    model: Any,
    engine: str,
    *,
    provider: str = "cpu",
    threads: int = 1,
    cache_dir: Path | None = None,
    compile: bool = False,
) -> PartsModel:
    """``model`` with its parts on ``engine``'s runtime (``ValueError`` for another name)."""
    if engine == "onnx":
        return PartsModel(
            model, OnnxParts(model, provider=provider, threads=threads, cache_dir=cache_dir)
        )
    if engine == "torch-compiled":
        return PartsModel(model, CompiledParts(model, compile=compile))
    raise ValueError(f"engine must be one of {', '.join(PARTS_ENGINES)}, got {engine!r}")


def profile_splits(profile: Any) -> tuple[int, ...]:
    """The splits of a profile's hybrid configurations (the parts an engine builds up front)."""
    return tuple(sorted({c.split for c in profile.configs if c.split is not None}))
