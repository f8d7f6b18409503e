"""The ``torch-compiled`` engine: the model with its frozen BatchNorms folded into the convolutions,
channels-last, and (optionally, see below) ``torch.compile`` on the convolutional parts.

:func:`fold_batchnorm` returns a copy of the model in which every (convolution, frozen BatchNorm)
pair of the backbone is one convolution with a bias (DCNv2 included: its weight and bias are scaled
the same way), the BatchNorms replaced by identities. :class:`CompiledParts` runs

- the vehicle part (stem + blocks 1..k) on that copy, channels-last, through ``torch.compile``
  (inductor, static shapes; compiled once per split on first use, the cost recorded in
  ``first_call_s``; inductor's own on-disk cache, ``TORCHINDUCTOR_CACHE_DIR`` or
  ``/tmp/torchinductor_<user>``, makes a later process's compile of the same graph cheaper);
- the cloud part: the rest of the backbone and the neck the same way (compiled per split), the BEV
  encoder and the decoder in eager torch with the sparse query selection (data-dependent lengths,
  which a static graph would have to compute densely at about 2.4x the work on nano), their
  deformable attention through the fused kernel of :mod:`common.compute.fused_attention` (one pass
  over the sampling points instead of grid_sample's sampled tensor; ``fused=False``, or a machine
  where it cannot be built, keeps the reference).

``torch.compile`` is off by default (``compile=True`` turns it on): measured on this project's
2-core CPU (nano, split 3, 1 thread, one process) the folded channels-last vehicle part took
180 ms against eager's 251 ms, and compiled 292 ms after a 78 s compile, so compiling did not help
here; folding and channels-last do.
Precision: fp32 compute at every precision (see :mod:`common.compute.onnx_engine`).
"""

from __future__ import annotations

import copy
import time
from typing import Any

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from common.compute.fused_attention import install_fused
from common.compute.parts import (
    BackbonePart,
    SparseCloud,
    VehiclePart,
    check_part,
    cloud_example,
)
from common.perception.model.dcn import ModulatedDeformConv2d
from common.perception.model.resnet import Bottleneck, Stem


def _fold_dcn(conv: ModulatedDeformConv2d, bn: nn.BatchNorm2d) -> ModulatedDeformConv2d:
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias - bn.running_mean * scale
    out = copy.deepcopy(conv)
    with torch.no_grad():
        out.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        bias = shift if conv.bias is None else conv.bias * scale + shift
        out.bias = nn.Parameter(bias.detach().clone(), requires_grad=False)
    return out


def _fold(conv: nn.Module, bn: nn.BatchNorm2d) -> nn.Module:
    if isinstance(conv, ModulatedDeformConv2d):
        return _fold_dcn(conv, bn)
    return fuse_conv_bn_eval(conv, bn)


def fold_batchnorm(model: Any) -> Any:
    """A copy of ``model`` with the backbone's BatchNorms folded into its convolutions."""
    out = copy.deepcopy(model).eval()
    out._local_copies.clear()
    backbone = out.img_backbone
    with torch.no_grad():
        for m in list(backbone.modules()):
            if isinstance(m, Bottleneck):
                for i in (1, 2, 3):
                    conv, bn = getattr(m, f"conv{i}"), getattr(m, f"bn{i}")
                    setattr(m, f"conv{i}", _fold(conv, bn))
                    setattr(m, f"bn{i}", nn.Identity())
                if m.downsample is not None:
                    m.downsample = nn.Sequential(_fold(m.downsample[0], m.downsample[1]))
            elif isinstance(m, Stem):  # its conv1/bn1 are registered on the ResNet (key names)
                m._parts = (_fold(backbone.conv1, backbone.bn1), nn.Identity())
                backbone.conv1, backbone.bn1 = m._parts
    return out


class _ChannelsLast(nn.Module):
    """The vehicle part on channels-last input, outputs back in the default layout."""

    def __init__(self, part: nn.Module) -> None:
        super().__init__()
        self.part = part

    def forward(self, images: torch.Tensor):
        x = images.contiguous(memory_format=torch.channels_last)
        return tuple(t.contiguous() for t in self.part(x))


class CompiledParts:
    """The parts on the folded, channels-last model, compiled (see the module docstring)."""

    name = "torch-compiled"

    def __init__(self, model: Any, *, compile: bool = False, fused: bool = True) -> None:
        self.model = fold_batchnorm(model).to(memory_format=torch.channels_last)
        self.compile = compile
        self.fused = install_fused(self.model, self.name) if fused else "off"
        self._vehicle: dict[int, Any] = {}
        self._cloud: dict[int, Any] = {}
        self.first_call_s: dict[str, float] = {}

    def _wrap(self, module: nn.Module):
        return torch.compile(module, dynamic=False) if self.compile else module

    def prepare(self, split: int, part: str) -> float:
        """Build (and compile, by running once on example inputs) the part; the seconds taken."""
        check_part(part)
        split = int(split)
        table = self._vehicle if part == "vehicle" else self._cloud
        if split in table:
            return 0.0
        t0 = time.perf_counter()
        if part == "vehicle":
            table[split] = self._wrap(_ChannelsLast(VehiclePart(self.model, split)).eval())
            with torch.inference_mode():
                table[split](self.model.example_inputs().images)
        else:
            rest = self._wrap(BackbonePart(self.model, split, channels_last=True).eval())
            table[split] = SparseCloud(self.model, split, rest)
            with torch.inference_mode():
                table[split](*cloud_example(self.model, split))
        took = time.perf_counter() - t0
        self.first_call_s[f"{part}-{split}"] = took
        return took

    def vehicle(self, split: int, images: torch.Tensor) -> list[torch.Tensor]:
        self.prepare(split, "vehicle")
        with torch.inference_mode():
            return list(self._vehicle[int(split)](images))

    def cloud(self, split: int, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        self.prepare(split, "cloud")
        with torch.inference_mode():
            return tuple(self._cloud[int(split)](*inputs))

    def backbone(self, split: int, tensors: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        """The cloud part's convolutional half alone (blocks split+1..n and the neck: the split's
        tensors of one frame in, the neck's levels out), as :meth:`cloud` runs it."""
        self.prepare(split, "cloud")
        with torch.inference_mode():
            return tuple(self._cloud[int(split)].backbone(*tensors))

    def describe(self) -> dict[str, Any]:
        return {
            "runtime": self.name, "compile": self.compile, "channels_last": True,
            "fused_attention": self.fused,
        }  # fmt: skip
