"""BEVFormer, splittable after any backbone block.

``run_local(inputs, k)`` runs the stem and blocks 1..k (the vehicle); ``run_cloud(feats, meta, k)``
runs blocks k+1..n, the FPN neck, the BEV encoder, the decoder and the NMS-free coder (the cloud);
``model(inputs)`` is the unsplit forward. All three take batched or unbatched input and run under
``torch.inference_mode()``.

Training (:mod:`common.perception.training`) uses :meth:`BEVFormer.forward_train`, the same
computation with autograd that returns every decoder layer's outputs, and
:meth:`BEVFormer.encode_into`, the BEV of a previous frame of the queue (no gradient) kept in a
:class:`BEVHistory` as inference keeps it.

The model computes on the device of its parameters (``model.to(device)``, :attr:`BEVFormer.device`):
images and received features are moved there once (without blocking where they are in pinned
memory); the detections come back on the CPU.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from common.perception.detections import Detections
from common.perception.model.checkpoint import load_checkpoint
from common.perception.model.coder import decode
from common.perception.model.configs import ModelConfig
from common.perception.model.errors import ModelInputError
from common.perception.model.features import (
    SplitFeatures,
    all_finite,
    dequantize,
    policy,
    quantize,
)
from common.perception.model.fpn import FPN
from common.perception.model.head import BEVFormerHead
from common.perception.model.history import BEVHistory, relative_can_bus
from common.perception.model.inputs import FrameMeta, ModelInputs, check_meta, synthetic_meta
from common.perception.model.resnet import ResNet


def _stride2(n: int) -> int:
    return (n + 1) // 2


class BEVFormer(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.config = cfg
        self.img_backbone = ResNet(cfg)
        self.img_neck = FPN(
            [cfg.stage_channels(i) for i in cfg.out_indices], cfg.embed_dims, cfg.num_outs
        )
        self.pts_bbox_head = BEVFormerHead(cfg)
        self._local_copies: dict[tuple[torch.dtype, str], list[nn.Module]] = {}
        self.eval()

    # ----------------------------------------------------------------- geometry
    @property
    def device(self) -> torch.device:
        """Where the model computes: the device of its parameters."""
        return self.pts_bbox_head.code_weights.device

    def _to_device(self, t: torch.Tensor) -> torch.Tensor:
        return t.to(self.device, non_blocking=t.device.type == "cpu" and t.is_pinned())

    @property
    def num_blocks(self) -> int:
        return self.config.num_blocks

    def stage_shape(self, stage: int) -> tuple[int, int, int]:
        """(C, h, w) of a backbone stage's output for this configuration's image size."""
        h, w = self.config.image_size
        h, w = _stride2(_stride2(h)), _stride2(_stride2(w))
        for _ in range(stage):
            h, w = _stride2(h), _stride2(w)
        return self.config.stage_channels(stage), h, w

    def block_stage(self, k: int) -> int:
        """The stage (0-based) block k (1-based) belongs to."""
        return next(s for s, end in enumerate(self.config.stage_ends) if k <= end)

    def split_layout(self, k: int) -> dict[str, tuple[int, int, int]]:
        """Names and per-camera (C, h, w) of the tensors a split after block k sends."""
        self._check_split(k)
        layout = {"x": self.stage_shape(self.block_stage(k))}
        for s in self.config.out_indices:
            if self.config.stage_ends[s] < k:
                layout[f"c{s + 2}"] = self.stage_shape(s)
        return layout

    def _check_split(self, k) -> None:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise ModelInputError(f"split must be an integer block index, got {k!r}")
        if not 1 <= int(k) <= self.num_blocks:
            raise ModelInputError(f"split {k} out of range 1..{self.num_blocks}")

    # ------------------------------------------------------------------- inputs
    def example_inputs(self, seed: int = 0, batch: int | None = None) -> ModelInputs:
        """Synthetic normalised images plus a plausible six-camera rig and ego pose."""
        cfg = self.config
        n = 1 if batch is None else batch
        if n < 1:
            raise ModelInputError(f"batch must be at least 1, got {batch}")
        imgs, metas = [], []
        for i in range(n):  # sample i depends on (seed, i) only: batch=None equals sample 0
            rng = np.random.default_rng([seed, i])
            imgs.append(rng.standard_normal((cfg.num_cams, 3, *cfg.image_size), dtype=np.float32))
            metas.append(
                synthetic_meta(
                    rng, cfg.image_size, cfg.original_size, cfg.num_cams, f"scene-{seed}-{i}"
                )
            )
        imgs = np.stack(imgs)
        images = torch.from_numpy(imgs)
        if batch is None:
            return ModelInputs(images=images[0], meta=metas[0])
        return ModelInputs(images=images, meta=metas)

    def _check_images(self, inputs: ModelInputs) -> tuple[torch.Tensor, list[FrameMeta], bool]:
        if not isinstance(inputs, ModelInputs):
            raise ModelInputError(f"expected ModelInputs, got {type(inputs).__name__}")
        x = inputs.images
        cfg = self.config
        if not isinstance(x, torch.Tensor):
            raise ModelInputError(f"images must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype != torch.float32:
            raise ModelInputError(f"images must be float32, got {x.dtype}")
        if x.dim() not in (4, 5):
            raise ModelInputError(f"images must be (6,3,H,W) or (B,6,3,H,W), got {tuple(x.shape)}")
        batched = x.dim() == 5
        xb = x if batched else x[None]
        b, n, c, h, w = xb.shape
        if n != cfg.num_cams:
            raise ModelInputError(f"images have {n} cameras, the model expects {cfg.num_cams}")
        if c != 3:
            raise ModelInputError(f"images have {c} channels, expected 3")
        if (h, w) != tuple(cfg.image_size):
            raise ModelInputError(
                f"images are {h}x{w}, model {cfg.name!r} expects {cfg.image_size[0]}x"
                f"{cfg.image_size[1]} (padded network input)"
            )
        if b < 1:
            raise ModelInputError("empty batch")
        metas = check_meta(inputs.meta, batched, b, cfg.num_cams, cfg.image_size)
        return xb, metas, batched

    # ---------------------------------------------------------------- backbone
    def _units(self, dtype: torch.dtype) -> list[nn.Module]:
        if dtype == torch.float32:
            return self.img_backbone.units()
        key = (dtype, str(self.device))  # a copy made before model.to(device) is not reused
        if key not in self._local_copies:
            self._local_copies[key] = copy.deepcopy(self.img_backbone).to(dtype).units()
        return self._local_copies[key]

    def _run_blocks(self, x, units, start: int, stop: int, outs: dict[int, torch.Tensor]):
        """Run units[start:stop] (unit 0 = stem, unit i = block i); record needed stage outputs."""
        ends = {self.config.stage_ends[s]: s for s in self.config.out_indices}
        for i in range(start, stop):
            x = units[i](x)
            if i in ends:
                outs[ends[i]] = x
        return x

    def priors(self, metas, histories):
        """Per sample, the previous BEV (or None) and the CAN bus with deltas (histories reset
        when stale)."""
        cfg = self.config
        prevs, can_bus = [], []
        for m, hist in zip(metas, histories, strict=True):
            if hist is None:
                prevs.append(None)
                can_bus.append(relative_can_bus(m, None))
            else:
                prev, cb = hist.prior(m, (cfg.bev_h * cfg.bev_w, cfg.embed_dims))
                prevs.append(prev)
                can_bus.append(cb)
        return prevs, can_bus

    def finish(self, metas, histories, bev, cls, boxes):
        """Keep each sample's BEV in its history, and decode the detections."""
        for m, hist, bv in zip(metas, histories, bev, strict=True):
            if hist is not None:
                hist.update(m, bv)
        return decode(cls, boxes, self.config, [m.lidar2ego for m in metas])

    def _head(self, stage_outs, metas, histories):
        cfg = self.config
        b = len(metas)
        prevs, can_bus = self.priors(metas, histories)
        with_prev = [p is not None for p in prevs]
        if any(with_prev) and not all(with_prev):
            # The encoder takes a previous BEV for the whole batch or for none of it: a batch
            # mixing samples with and without one runs sample by sample.
            return self._head_mixed(stage_outs, metas, histories)
        prev_bev = torch.stack(prevs) if all(with_prev) else None
        feats = [stage_outs[s] for s in cfg.out_indices]
        mlvl = [f.view(b, cfg.num_cams, *f.shape[1:]) for f in self.img_neck(feats)]
        dev = self.device
        lidar2img = torch.from_numpy(np.stack([m.lidar2img for m in metas])).to(dev, torch.float32)
        cb = torch.from_numpy(np.stack(can_bus)).to(dev, torch.float32)
        bev, cls, boxes = self.pts_bbox_head(mlvl, lidar2img, cfg.image_size, cb, prev_bev)
        return self.finish(metas, histories, bev, cls, boxes)

    def _head_mixed(self, stage_outs, metas, histories):
        out = []
        for i in range(len(metas)):
            sub = {
                s: t[i * self.config.num_cams : (i + 1) * self.config.num_cams]
                for s, t in stage_outs.items()
            }
            out += self._head(sub, [metas[i]], [histories[i]])
        return out

    @staticmethod
    def _histories(history, b: int, batched: bool):
        if history is None:
            return [None] * b
        if batched:
            if not isinstance(history, (list, tuple)) or len(history) != b:
                raise ModelInputError(f"batched input needs a list of {b} BEVHistory (or None)")
            hs = list(history)
        else:
            hs = [history]
        for h in hs:
            if h is not None and not isinstance(h, BEVHistory):
                raise ModelInputError(f"history must be a BEVHistory, got {type(h).__name__}")
        return hs

    # ---------------------------------------------------------------- public API
    def forward(self, inputs: ModelInputs, history=None):
        """The unsplit model: Detections (unbatched) or a list of them (batched)."""
        with torch.inference_mode():
            xb, metas, batched = self._check_images(inputs)
            b = xb.shape[0]
            hs = self._histories(history, b, batched)
            units = self._units(torch.float32)
            outs: dict[int, torch.Tensor] = {}
            self._run_blocks(self._to_device(xb.flatten(0, 1)), units, 0, len(units), outs)
            dets = self._head(outs, metas, hs)
        return dets if batched else dets[0]

    def forward_train(self, inputs: ModelInputs, history=None, *, extra_queries=None, groups=1):
        """The unsplit model with autograd, in the module's current mode (``train()``): the BEV
        (B, H*W, C), every decoder layer's class logits (L, B, Q', K) and boxes (L, B, Q', 10),
        centres in metres in the LiDAR frame (see :meth:`BEVFormerHead.forward_train` for the
        query groups). ``history`` as in :meth:`forward` gives the previous BEV and the CAN-bus
        deltas; it is not updated. Unbatched input gives B = 1."""
        metas, hs, mlvl, lidar2img, can_bus = self._train_inputs(inputs, history)
        prev, has_prev = self._stack_priors(metas, hs)
        return self.pts_bbox_head.forward_train(
            mlvl, lidar2img, self.config.image_size, can_bus, prev, has_prev, extra_queries, groups
        )

    def encode_into(self, inputs: ModelInputs, history) -> torch.Tensor:
        """The BEV of a frame without gradient, kept in ``history`` (a previous frame of a
        training queue: upstream's ``obtain_history_bev``); returns it (B, H*W, C)."""
        with torch.no_grad():
            metas, hs, mlvl, lidar2img, can_bus = self._train_inputs(inputs, history)
            prev, has_prev = self._stack_priors(metas, hs)
            bev = self.pts_bbox_head.encode(
                mlvl, lidar2img, self.config.image_size, can_bus, prev, has_prev
            )
            for m, hist, bv in zip(metas, hs, bev, strict=True):
                if hist is not None:
                    hist.update(m, bv)
        return bev

    def _train_inputs(self, inputs: ModelInputs, history):
        """Checked metas and histories, the FPN features (B, cams, C, h, w) per level, lidar2img
        and the CAN bus with deltas (histories reset when stale)."""
        cfg = self.config
        xb, metas, batched = self._check_images(inputs)
        b = xb.shape[0]
        hs = self._histories(history, b, batched)
        outs: dict[int, torch.Tensor] = {}
        units = self.img_backbone.units()
        self._run_blocks(self._to_device(xb.flatten(0, 1)), units, 0, len(units), outs)
        feats = [outs[s] for s in cfg.out_indices]
        mlvl = [f.view(b, cfg.num_cams, *f.shape[1:]) for f in self.img_neck(feats)]
        dev = self.device
        _, can_bus = self.priors(metas, hs)
        lidar2img = torch.from_numpy(np.stack([m.lidar2img for m in metas])).to(dev, torch.float32)
        cb = torch.from_numpy(np.stack(can_bus)).to(dev, torch.float32)
        return metas, hs, mlvl, lidar2img, cb

    def _stack_priors(self, metas, histories):
        """The previous BEVs as one (B, H*W, C) tensor (zeros where a sample has none, marked by
        ``has_prev``), or None when no sample has one."""
        cfg = self.config
        shape = (cfg.bev_h * cfg.bev_w, cfg.embed_dims)
        prevs = [None if h is None else h.prev_bev for h in histories]
        if all(p is None for p in prevs):
            return None, None
        dev = self.device
        stacked = torch.stack(
            [torch.zeros(shape, device=dev) if p is None else p.to(dev) for p in prevs]
        )
        if all(p is not None for p in prevs):
            return stacked, None
        return stacked, torch.tensor([p is not None for p in prevs], device=dev)

    def run_local(self, inputs: ModelInputs, split: int, precision: str = "fp32") -> SplitFeatures:
        """Stem + blocks 1..split at ``precision`` (see :mod:`common.perception.model.features`)."""
        self._check_split(split)
        p = policy(precision, self.device)
        with torch.inference_mode():
            xb, _, batched = self._check_images(inputs)
            b, n = xb.shape[:2]
            units = self._units(p.compute)
            outs: dict[int, torch.Tensor] = {}
            x = self._to_device(xb.flatten(0, 1)).to(p.compute)
            x = self._run_blocks(x, units, 0, int(split) + 1, outs)
            named = {"x": x}
            for s in self.config.out_indices:
                if self.config.stage_ends[s] < split:
                    named[f"c{s + 2}"] = outs[s]
            tensors, scales = {}, {}
            for name, t in named.items():
                t = t.view(b, n, *t.shape[1:]) if batched else t
                tensors[name], scales[name] = quantize(t, p)
        return SplitFeatures(split=int(split), precision=p.name, tensors=tensors, scales=scales)

    def run_cloud(self, feats: SplitFeatures, meta, split: int, history=None):
        """Blocks split+1..n, neck, BEV encoder, decoder and coder, in float32 on the model's
        device (the features are moved there once)."""
        with torch.inference_mode():
            flat, metas, hs, batched = self.cloud_inputs(feats, meta, split, history)
            outs = {int(name[1:]) - 2: t for name, t in flat.items() if name != "x"}
            x = flat["x"]
            units = self._units(torch.float32)
            k = int(split)
            s_k = self.block_stage(k)
            if self.config.stage_ends[s_k] == k and s_k in self.config.out_indices:
                outs[s_k] = x
            self._run_blocks(x, units, k + 1, len(units), outs)
            dets = self._head(outs, metas, hs)
        return dets if batched else dets[0]

    def cloud_inputs(self, feats: SplitFeatures, meta, split: int, history=None):
        """``run_cloud``'s checks: the dequantized float32 tensors (name -> (B*6, C, h, w), in the
        split's layout order, on the model's device), the frame metas, the histories and whether
        the input is batched."""
        self._check_split(split)
        if not isinstance(feats, SplitFeatures):
            raise ModelInputError(f"expected SplitFeatures, got {type(feats).__name__}")
        if feats.split != split:
            raise ModelInputError(f"features were cut after block {feats.split}, not {split}")
        layout = self.split_layout(int(split))
        if list(feats.tensors) != list(layout):
            raise ModelInputError(
                f"split {split} needs tensors {list(layout)}, got {list(feats.tensors)}"
            )
        cfg = self.config
        with torch.inference_mode():
            first = feats.tensors["x"]
            batched = isinstance(first, torch.Tensor) and first.dim() == 5
            lead = tuple(first.shape[:2]) if batched else (cfg.num_cams,)
            b = lead[0] if batched else 1
            flat = {}
            for name, shape in layout.items():
                t = feats.tensors[name]
                if not isinstance(t, torch.Tensor):
                    raise ModelInputError(f"feature {name!r} is not a tensor")
                want = (*lead, *shape)
                if tuple(t.shape) != want:
                    raise ModelInputError(
                        f"feature {name!r} has shape {tuple(t.shape)}, want {want}"
                    )
                scale = float(feats.scales.get(name, 1.0))
                if not math.isfinite(scale) or scale <= 0:
                    raise ModelInputError(f"feature {name!r} has a bad scale {scale!r}")
                real = dequantize(self._to_device(t), scale, torch.float32)
                if not all_finite(real):
                    raise ModelInputError(f"feature {name!r} holds non-finite values")
                flat[name] = real.reshape(-1, *shape)
            metas = check_meta(meta, batched, b, cfg.num_cams, cfg.image_size)
            hs = self._histories(history, b, batched)
        return flat, metas, hs, batched


def load_into(model: BEVFormer, checkpoint: str | Path, *, trust: bool = False):
    report = load_checkpoint(model, checkpoint, trust=trust)
    model._local_copies.clear()
    return report


__all__ = ["BEVFormer", "Detections", "load_into"]
