"""The model's two parts as graphs with fixed inputs, and a model whose parts run on a runtime.

:class:`VehiclePart` is the stem and blocks 1..k on one frame's six images (fp32), returning the
split's tensors in the layout order (``x`` first, then ``c3``/``c4`` where the neck needs them).
:class:`BackbonePart` is the cloud part's convolutional half (blocks k+1..n and the neck: the
split's tensors in, the neck's levels out); :class:`SparseCloud` runs a backbone (any runtime's)
and then the BEV head in torch with the sparse query selection of the eager model.
:class:`CloudPart` is the rest at split k on one frame: blocks k+1..n, the neck, the BEV encoder
(spatial cross-attention computed densely with masks: static shapes) and the decoder, returning the
BEV, the class logits and the boxes. Its inputs are the split's tensors, ``lidar2img``, the CAN bus,
the previous BEV *already aligned* (rotated by the yaw change, zeros without one), the shift of
the reference points and ``has_prev``: the temporal alignment (one nearest-neighbour rotation and
the shift, in float64 as the eager model computes them) is done outside the graph, by
:func:`cloud_graph_inputs`; the NMS-free box decoding (top-k, numpy) is done outside too, by the
model's :meth:`~common.perception.model.bevformer.BEVFormer.finish`.

:class:`PartsModel` is a BEVFormer whose parts run on a :class:`PartsRuntime` (ONNX Runtime, the
compiled torch modules): it keeps the model's checks, its precision policy (the vehicle part
computes in fp32 here; the transmitted tensors are quantized by the same
:func:`~common.perception.model.features.quantize`, so frames are identical in format across
engines), its histories and its decoding, so the pipelines take it in place of the model.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, Protocol

import torch
from torch import nn

from common.perception.model.attention import SpatialCrossAttention
from common.perception.model.dcn import ModulatedDeformConv2d
from common.perception.model.features import SplitFeatures, policy, quantize
from common.perception.model.history import relative_can_bus

#: The cloud graph's inputs after the split's tensors, in order.
CLOUD_EXTRA_INPUTS = ("lidar2img", "can_bus", "prev_bev", "shift", "has_prev")
#: The cloud graph's outputs.
CLOUD_OUTPUTS = ("bev", "cls_logits", "boxes")
#: The two parts, and the cloud part's convolutional half (blocks k+1..n and the neck).
PARTS = ("vehicle", "cloud", "backbone")


def check_part(part: str) -> str:
    if part not in PARTS:
        raise ValueError(f"part must be one of {', '.join(PARTS)}, got {part!r}")
    return part


class VehiclePart(nn.Module):
    """Stem + blocks 1..split: images (6, 3, H, W) -> the split's tensors (6, C, h, w)."""

    def __init__(self, model: Any, split: int) -> None:
        super().__init__()
        model._check_split(split)
        self.model, self.split = model, int(split)
        self.names = list(model.split_layout(self.split))
        self.units = nn.ModuleList(model.img_backbone.units()[: self.split + 1])

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs: dict[int, torch.Tensor] = {}
        x = self.model._run_blocks(images, list(self.units), 0, self.split + 1, outs)
        cfg = self.model.config
        extra = [outs[s] for s in cfg.out_indices if cfg.stage_ends[s] < self.split]
        return (x, *extra)


def backbone_outputs(model: Any) -> list[str]:
    """The backbone part's output names: the neck's levels, finest first."""
    return [f"level{i}" for i in range(model.config.num_outs)]


class BackbonePart(nn.Module):
    """Blocks split+1..n and the neck on one frame: the split's tensors -> the neck's levels
    (6, C, h_l, w_l). ``channels_last`` runs it in that memory format (outputs contiguous)."""

    def __init__(self, model: Any, split: int, *, channels_last: bool = False) -> None:
        super().__init__()
        model._check_split(split)
        self.model, self.split, self.channels_last = model, int(split), channels_last
        self.names = list(model.split_layout(self.split))
        self.units = nn.ModuleList(model.img_backbone.units())
        self.neck = model.img_neck

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        cfg = self.model.config
        if self.channels_last:
            tensors = tuple(t.contiguous(memory_format=torch.channels_last) for t in tensors)
        feats = dict(zip(self.names, tensors, strict=True))
        outs = {int(name[1:]) - 2: t for name, t in feats.items() if name != "x"}
        x, k = feats["x"], self.split
        s_k = self.model.block_stage(k)
        if cfg.stage_ends[s_k] == k and s_k in cfg.out_indices:
            outs[s_k] = x
        self.model._run_blocks(x, list(self.units), k + 1, len(self.units), outs)
        return tuple(f.contiguous() for f in self.neck([outs[s] for s in cfg.out_indices]))


class SparseCloud:
    """The cloud graph's inputs -> (bev, cls, boxes): ``backbone`` (split tensors -> the neck's
    levels, on any runtime), then ``model``'s BEV head in torch with the sparse query selection
    (data-dependent lengths: the eager model's arithmetic, not the dense graph's)."""

    def __init__(self, model: Any, split: int, backbone) -> None:
        self.model, self.backbone = model, backbone
        self.n = len(model.split_layout(split))

    def __call__(self, *inputs: torch.Tensor):
        cfg = self.model.config
        levels = self.backbone(*inputs[: self.n])
        lidar2img, can_bus, prev_bev, shift, has_prev = inputs[self.n :]
        mlvl = [f.view(1, cfg.num_cams, *f.shape[1:]) for f in levels]
        head = self.model.pts_bbox_head
        if not bool(has_prev.all()):  # as the eager model: no previous BEV at all
            prev_bev, has_prev = None, None
        return head.forward_aligned(
            mlvl, lidar2img, cfg.image_size, can_bus, prev_bev, shift, has_prev
        )


class CloudPart(nn.Module):
    """Blocks split+1..n, neck, encoder (dense) and decoder on one frame (batch 1)."""

    def __init__(self, model: Any, split: int) -> None:
        super().__init__()
        self.model, self.split = model, int(split)
        self.backbone = BackbonePart(model, split)
        self.n = len(self.backbone.names)
        self.head = model.pts_bbox_head

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.model.config
        levels = self.backbone(*inputs[: self.n])
        lidar2img, can_bus, prev_bev, shift, has_prev = inputs[self.n :]
        mlvl = [f.view(1, cfg.num_cams, *f.shape[1:]) for f in levels]
        return self.head.forward_aligned(
            mlvl, lidar2img, cfg.image_size, can_bus, prev_bev, shift, has_prev
        )


def dense_copy(model: Any) -> Any:
    """A deep copy of ``model`` whose spatial cross-attentions run densely (static shapes) and
    whose deformable convolutions run as one operator each (ONNX's ``DeformConv`` when exported)."""
    out = copy.deepcopy(model)
    out._local_copies.clear()
    for m in out.modules():
        if isinstance(m, SpatialCrossAttention):
            m.dense = True
        elif isinstance(m, ModulatedDeformConv2d):
            m.as_op = True
    return out.eval()


def vehicle_example(model: Any, seed: int = 0) -> tuple[torch.Tensor]:
    return (model.example_inputs(seed=seed).images,)


def cloud_graph_inputs(model: Any, tensors: Sequence[torch.Tensor], meta: Any, prev, can_bus):
    """The cloud graph's inputs for one frame: its split tensors (6, C, h, w) float32, its meta,
    its previous BEV ((H*W, C) or None) and CAN bus (from ``model.priors``)."""
    cfg = model.config
    cb = torch.from_numpy(can_bus[None]).to(torch.float32)
    transformer = model.pts_bbox_head.transformer
    prev_b = None if prev is None else prev[None].to(torch.float32)
    aligned, shift = transformer.align_prev(cb, prev_b)
    if aligned is None:
        aligned = torch.zeros(1, cfg.bev_h * cfg.bev_w, cfg.embed_dims)
    lidar2img = torch.from_numpy(meta.lidar2img[None]).to(torch.float32)
    has_prev = torch.tensor([prev is not None])
    return (*tensors, lidar2img, cb, aligned, shift.to(torch.float32), has_prev)


def cloud_example(model: Any, split: int, *, with_prev: bool = True, seed: int = 0):
    """Example inputs of the cloud graph at ``split`` (a previous BEV when ``with_prev``)."""
    inputs = model.example_inputs(seed=seed)
    with torch.inference_mode():
        feats = model.run_local(inputs, split, "fp32")
    tensors = [feats.tensors[n] for n in model.split_layout(split)]
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    prev = torch.randn(cfg.bev_h * cfg.bev_w, cfg.embed_dims, generator=g) if with_prev else None
    cb = relative_can_bus(inputs.meta, None)
    if with_prev:
        cb[:3] = (1.5, -0.4, 0.0)
        cb[-1] = 3.0
    return cloud_graph_inputs(model, tensors, inputs.meta, prev, cb)


class PartsRuntime(Protocol):
    """Runs the two parts at a split (both on one frame)."""

    name: str

    def vehicle(self, split: int, images: torch.Tensor) -> list[torch.Tensor]: ...

    def cloud(self, split: int, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]: ...

    def prepare(self, split: int, part: str) -> float:
        """Build the part (export, compile) if not built yet; the seconds it took (0 if built)."""
        ...

    def describe(self) -> dict[str, Any]: ...


def _stacked(frames: list[torch.Tensor]) -> torch.Tensor:
    """The frames' tensors along a new batch dimension; one frame's as a view (a split tensor is
    up to hundreds of MB, and ``stack`` would copy it)."""
    return frames[0].unsqueeze(0) if len(frames) == 1 else torch.stack(frames)


class PartsModel:
    """``model`` with its vehicle and cloud parts run by ``runtime`` (see the module docstring).

    Takes what the model takes (``run_local``, ``run_cloud``, the unsplit call for onboard runs:
    the vehicle part at the last block then the cloud part) and gives the same results up to the
    runtime's arithmetic.
    """

    def __init__(self, model: Any, runtime: PartsRuntime) -> None:
        self.model, self.runtime = model, runtime
        self.config = model.config

    @property
    def num_blocks(self) -> int:
        return self.model.num_blocks

    def split_layout(self, k: int):
        return self.model.split_layout(k)

    def prepare(self, splits, parts=("vehicle", "cloud")) -> float:
        """Build (export, compile) the parts at ``splits`` now, not at their first frame; the
        seconds it took."""
        return sum(self.runtime.prepare(int(k), p) for k in splits for p in parts)

    def example_inputs(self, seed: int = 0, batch: int | None = None):
        return self.model.example_inputs(seed=seed, batch=batch)

    def _vehicle_fp32(self, inputs: Any, split: int):
        xb, metas, batched = self.model._check_images(inputs)
        names = list(self.model.split_layout(split))
        per_frame = [self.runtime.vehicle(int(split), frame) for frame in xb]
        named = {n: _stacked([f[i] for f in per_frame]) for i, n in enumerate(names)}
        return named, metas, batched

    def run_local(self, inputs: Any, split: int, precision: str = "fp32") -> SplitFeatures:
        self.model._check_split(split)
        p = policy(precision)
        with torch.inference_mode():
            named, _, batched = self._vehicle_fp32(inputs, split)
            tensors, scales = {}, {}
            for name, t in named.items():
                t = t if batched else t[0]
                tensors[name], scales[name] = quantize(t.to(p.compute), p)
        return SplitFeatures(split=int(split), precision=p.name, tensors=tensors, scales=scales)

    def _cloud(self, split: int, flat: dict[str, torch.Tensor], metas, hs):
        model, cams = self.model, self.config.num_cams
        prevs, can_bus = model.priors(metas, hs)
        outs = []
        for i, meta in enumerate(metas):
            tensors = [t[i * cams : (i + 1) * cams] for t in flat.values()]
            graph_in = cloud_graph_inputs(model, tensors, meta, prevs[i], can_bus[i])
            outs.append(self.runtime.cloud(int(split), graph_in))
        bev, cls, boxes = (torch.cat([o[j] for o in outs]) for j in range(3))
        return model.finish(metas, hs, bev, cls, boxes)

    def run_cloud(self, feats: SplitFeatures, meta, split: int, history=None):
        with torch.inference_mode():
            flat, metas, hs, batched = self.model.cloud_inputs(feats, meta, split, history)
            dets = self._cloud(int(split), flat, metas, hs)
        return dets if batched else dets[0]

    def __call__(self, inputs: Any, history=None):
        """The whole model: the vehicle part at the last block, then the cloud part."""
        n = self.model.num_blocks
        with torch.inference_mode():
            named, metas, batched = self._vehicle_fp32(inputs, n)
            hs = self.model._histories(history, len(metas), batched)
            flat = {k: v.flatten(0, 1) for k, v in named.items()}
            dets = self._cloud(n, flat, metas, hs)
        return dets if batched else dets[0]


class TorchParts:
    """The parts in torch eager (the dense cloud graph as exported): the runtimes' reference."""

    name = "torch-parts"

    def __init__(self, model: Any) -> None:
        self.model = dense_copy(model)
        self._parts: dict[tuple[int, str], nn.Module] = {}

    def _part(self, split: int, part: str) -> nn.Module:
        key = (split, part)
        if key not in self._parts:
            cls = VehiclePart if part == "vehicle" else CloudPart
            self._parts[key] = cls(self.model, split).eval()
        return self._parts[key]

    def prepare(self, split: int, part: str) -> float:
        self._part(split, part)
        return 0.0

    def vehicle(self, split: int, images: torch.Tensor) -> list[torch.Tensor]:
        with torch.inference_mode():
            return list(self._part(split, "vehicle")(images))

    def cloud(self, split: int, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        with torch.inference_mode():
            return tuple(self._part(split, "cloud")(*inputs))

    def describe(self) -> dict[str, Any]:
        return {"runtime": self.name}
