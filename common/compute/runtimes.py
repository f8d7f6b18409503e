"""The engines that run the model's parts on another runtime, by name.

:func:`parts_model` wraps a BEVFormer for the ``onnx`` engine
(:class:`~common.compute.onnx_engine.OnnxParts`) or the ``torch-compiled`` engine
(:class:`~common.compute.compiled.CompiledParts`); the torch engines' classes then run it as they
run the model (:mod:`common.compute.torch_engine`). :func:`model_and_compute` is what a node
builds from its compute settings: the model and what runs it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from common.compute.compiled import CompiledParts
from common.compute.onnx_engine import OnnxParts
from common.compute.parts import PartsModel
from common.perception.device import resolve_device
from common.perception.model import build_model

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


class ComputeSettings(Protocol):
    """The compute fields of a node's settings (``common.cli.compute_settings.ComputeFields``)."""

    engine: str
    onnx_provider: str
    onnx_cache: Path | None
    model: str
    checkpoint: Path | None
    trust_checkpoint: bool
    temporal_shift: Any
    threads: int
    device: str


def model_and_compute(s: ComputeSettings, model: Any = None) -> tuple[Any, Any]:
    """The model of the settings (built from ``model``, ``checkpoint``, ``trust_checkpoint`` and
    ``temporal_shift`` unless given, moved to ``device``) and what computes with it on ``engine``
    (the model itself for ``torch``). ``DeviceError`` names ``--device`` when it is not there."""
    device = resolve_device(s.device, "--device")
    if model is None:
        model = build_model(
            s.model, s.checkpoint, trust_checkpoint=s.trust_checkpoint,
            temporal_shift=s.temporal_shift,
        )  # fmt: skip
    if device.type != "cpu":
        model = model.to(device)
    if s.engine == "torch":
        return model, model
    compute = parts_model(
        model, s.engine, provider=s.onnx_provider, threads=s.threads, cache_dir=s.onnx_cache
    )
    return model, compute


def profile_splits(profile: Any) -> tuple[int, ...]:
    """The splits of a profile's hybrid configurations (the parts an engine builds up front)."""
    return tuple(sorted({c.split for c in profile.configs if c.split is not None}))
