"""ONNX export of the model's parts (:mod:`common.compute.parts`), cached on disk.

:func:`export_part` writes the vehicle or the cloud part at a split as an ONNX file with
``torch.onnx.export(..., dynamo=True)`` (opset 19), named inputs and outputs and static shapes (one
frame: six cameras). Files are cached under ``cache_dir`` (default :data:`DEFAULT_CACHE_DIR`,
``~/.cache/bevsplit/onnx``; ``BEVSPLIT_ONNX_CACHE`` overrides it) by model, part, split, compute
precision, weights hash and exporter version (:func:`cache_path`), written to a temporary name and
renamed, so a reader never sees half a file. The graphs compute in fp32 at every transmitted
precision (see :mod:`common.compute.onnx_engine`), so ``precision`` is ``"fp32"`` for every file this
CPU engine writes; it is in the key for the GPU providers' fp16 graphs.
"""

from __future__ import annotations

import hashlib
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from common.compute.parts import (
    CLOUD_EXTRA_INPUTS,
    CLOUD_OUTPUTS,
    BackbonePart,
    CloudPart,
    VehiclePart,
    backbone_outputs,
    check_part,
    cloud_example,
    vehicle_example,
)

#: 19: the first opset with ``DeformConv`` (DCNv2 as one operator; ONNX Runtime has a CPU kernel).
OPSET = 19
#: Bumped when the exported graphs change (their inputs, the dense attention...): old files miss.
GRAPH_VERSION = 4
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "bevsplit" / "onnx"


def default_cache_dir() -> Path:
    """``BEVSPLIT_ONNX_CACHE`` if set, else :data:`DEFAULT_CACHE_DIR`."""
    return Path(os.environ.get("BEVSPLIT_ONNX_CACHE") or DEFAULT_CACHE_DIR)


def weights_hash(model: Any) -> str:
    """The first 16 hex digits of a SHA-256 over the model's parameters and buffers."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def io_names(model: Any, split: int, part: str) -> tuple[list[str], list[str]]:
    """The graph's input and output names at ``split``."""
    layout = list(model.split_layout(split))
    if part == "vehicle":
        return ["images"], layout
    if part == "backbone":
        return layout, backbone_outputs(model)
    return [*layout, *CLOUD_EXTRA_INPUTS], list(CLOUD_OUTPUTS)


def cache_path(
    cache_dir: Path, model: Any, split: int, part: str, precision: str, whash: str
) -> Path:
    tag = torch.__version__.split("+")[0]
    name = f"{model.config.name}-{part}-s{int(split)}-{precision}-{whash}-g{GRAPH_VERSION}-t{tag}"
    return Path(cache_dir) / f"{name}.onnx"


def example_inputs(model: Any, split: int, part: str) -> tuple[torch.Tensor, ...]:
    if part == "vehicle":
        return vehicle_example(model)
    example = cloud_example(model, split)
    return example[: len(model.split_layout(split))] if part == "backbone" else example


def part_module(model: Any, split: int, part: str) -> torch.nn.Module:
    """The part as a module of ``model`` (a :func:`~common.compute.parts.dense_copy`)."""
    cls = {"vehicle": VehiclePart, "cloud": CloudPart, "backbone": BackbonePart}[check_part(part)]
    return cls(model, split).eval()


@dataclass(frozen=True)
class ExportResult:
    path: Path
    cached: bool  # found in the cache (not exported now)
    seconds: float  # the export's time (0 when cached)
    inputs: dict[str, tuple[int, ...]]
    outputs: dict[str, tuple[int, ...]]


def _translations() -> dict[Any, Any]:
    """The project's operators in ONNX: ``bevsplit::modulated_deform_conv2d`` (what
    :func:`~common.compute.parts.dense_copy`'s deformable convolutions run) as ``DeformConv``:
    bilinear sampling with zeros outside at each tap's displaced position, the mask applied,
    one group and one offset group, the (dy, dx) offsets of each tap in turn: the same layout
    and sampling as :func:`common.perception.model.dcn.deform_conv` (tests pin the equality)."""
    from onnxscript import opset19 as op  # lazy: part of the [onnx] extra

    def deform_conv(x, offset, mask, weight, bias, stride: int, padding: int, dilation: int):
        return op.DeformConv(  # the kernel's shape: the weight's
            x, weight, offset, bias, mask, strides=[stride, stride],
            pads=[padding] * 4, dilations=[dilation, dilation], group=1, offset_group=1,
        )  # fmt: skip

    return {torch.ops.bevsplit.modulated_deform_conv2d.default: deform_conv}


def export_part(
    dense_model: Any,
    split: int,
    part: str,
    *,
    precision: str = "fp32",
    cache_dir: Path | None = None,
    out: Path | None = None,
    whash: str | None = None,
) -> ExportResult:
    """The ONNX file of ``part`` at ``split`` (exported now, or found in the cache); with
    ``out`` also copied there. ``dense_model``: a :func:`~common.compute.parts.dense_copy`."""
    check_part(part)
    dense_model._check_split(split)
    whash = whash or weights_hash(dense_model)
    path = cache_path(cache_dir or default_cache_dir(), dense_model, split, part, precision, whash)
    example = example_inputs(dense_model, split, part)
    names_in, names_out = io_names(dense_model, split, part)
    module = part_module(dense_model, split, part)
    with torch.inference_mode():
        example_out = module(*example)
    shapes_in = {n: tuple(t.shape) for n, t in zip(names_in, example, strict=True)}
    shapes_out = {n: tuple(t.shape) for n, t in zip(names_out, example_out, strict=True)}
    cached = path.is_file()
    seconds = 0.0
    if not cached:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        t0 = time.perf_counter()
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module, example, str(tmp), dynamo=True, opset_version=OPSET,
                input_names=names_in, output_names=names_out, external_data=False,
                verbose=False, custom_translation_table=_translations(),
            )  # fmt: skip
        os.replace(tmp, path)
        seconds = time.perf_counter() - t0
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_bytes(path.read_bytes())
    return ExportResult(path, cached, seconds, shapes_in, shapes_out)
