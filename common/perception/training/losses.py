"""BEVFormer's detection loss: focal classification and L1 regression on every decoder layer.

As ``BEVFormerHead.loss`` / ``loss_single`` / ``get_targets`` / ``_get_target_single`` with
``bevformer_tiny.py``'s weights: per decoder layer, each sample's queries are matched to its ground
truth (:class:`~common.perception.training.assigner.HungarianAssigner3D`); the classification
loss is the sigmoid focal loss (alpha 0.25, gamma 2, weight 2.0) over every query and class,
divided by the number of matched queries in the batch (at least 1; upstream's ``cls_avg_factor``
with ``bg_cls_weight = 0``); the regression loss is the L1 distance between the matched queries'
codes and the normalised ground truth, weighted by ``code_weights`` (1 for the first eight
entries, 0.2 for the velocity), divided by the same count, times 0.25. The final layer's pair is
``loss_cls`` / ``loss_bbox``, layer ``i`` before it ``d{i}.loss_cls`` / ``d{i}.loss_bbox``; the
total is their sum. With ``groups`` G (Group DETR) the queries form G equal groups, each matched
and weighed on its own, and every part is the mean over the groups (``BEVFormerHead_GroupDETR``).

One difference from upstream, on purpose: upstream passes each loss through ``nan_to_num``, which
turns a diverged step into a zero loss; here a non-finite loss stays so that the loop stops on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from common.perception.model.head import CODE_WEIGHTS
from common.perception.training.assigner import (
    FOCAL_ALPHA,
    FOCAL_GAMMA,
    HungarianAssigner3D,
    normalize_bbox,
)
from common.perception.training.data import GroundTruth

CLS_LOSS_WEIGHT = 2.0
BBOX_LOSS_WEIGHT = 0.25


def sigmoid_focal_loss(
    logits: torch.Tensor, labels: torch.Tensor, avg_factor: float,
    alpha: float = FOCAL_ALPHA, gamma: float = FOCAL_GAMMA,
) -> torch.Tensor:  # fmt: skip
    """(M, K) logits, (M,) labels in 0..K (K: background) -> the summed focal loss / avg_factor."""
    k = logits.shape[1]
    target = F.one_hot(labels, k + 1)[:, :k].to(logits.dtype)
    p = logits.sigmoid()
    pt = (1 - p) * target + p * (1 - target)
    weight = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (bce * weight).sum() / avg_factor


def weighted_l1_loss(pred, target, weight, avg_factor: float) -> torch.Tensor:
    """Sum of ``|pred - target| * weight`` / avg_factor (mmdet's ``L1Loss`` with weights)."""
    if target.numel() == 0:
        return pred.sum() * 0
    return ((pred - target).abs() * weight).sum() / avg_factor


@dataclass(frozen=True)
class SampleTargets:
    """One sample's targets for one layer: the class of every query (background = K), and the
    matched queries with their ground-truth boxes (upstream's ``_get_target_single``)."""

    labels: torch.Tensor  # (Q,) long
    pos: torch.Tensor  # (P,) long, the matched queries
    pos_boxes: torch.Tensor  # (P, 9) their ground-truth boxes


@dataclass(frozen=True)
class BatchTargets:
    labels: torch.Tensor  # (B*Q,)
    pos: torch.Tensor  # (P,) indices into the flattened B*Q queries
    pos_boxes: torch.Tensor  # (P, 9)

    @property
    def num_pos(self) -> int:
        return int(self.pos.numel())


def target_single(
    logits: torch.Tensor, codes: torch.Tensor, gt: tuple[torch.Tensor, torch.Tensor],
    assigner: HungarianAssigner3D,
) -> SampleTargets:  # fmt: skip
    gt_boxes, gt_labels = gt
    a = assigner.assign(logits, codes, gt_boxes, gt_labels)
    return SampleTargets(a.labels(gt_labels, logits.shape[1]), a.queries, gt_boxes[a.gts])


def get_targets(logits, codes, gts, assigner) -> BatchTargets:
    """Targets of a batch for one layer: logits (B, Q, K), codes (B, Q, 10)."""
    q = logits.shape[1]
    per = [target_single(logits[i], codes[i], gt, assigner) for i, gt in enumerate(gts)]
    return BatchTargets(
        labels=torch.cat([t.labels for t in per]),
        pos=torch.cat([t.pos + i * q for i, t in enumerate(per)]),
        pos_boxes=torch.cat([t.pos_boxes for t in per]).to(codes.dtype),
    )


def loss_single(logits, codes, gts, assigner, code_weights):
    """(loss_cls, loss_bbox) of one decoder layer: logits (B, Q, K), codes (B, Q, 10)."""
    t = get_targets(logits, codes, gts, assigner)
    avg = float(max(t.num_pos, 1))
    flat_logits = logits.reshape(-1, logits.shape[-1])
    loss_cls = CLS_LOSS_WEIGHT * sigmoid_focal_loss(flat_logits, t.labels.to(logits.device), avg)
    target = normalize_bbox(t.pos_boxes)
    finite = torch.isfinite(target).all(-1)
    pred = codes.reshape(-1, codes.shape[-1])[t.pos][finite]
    weight = code_weights.to(pred.dtype).expand_as(pred)
    loss_bbox = BBOX_LOSS_WEIGHT * weighted_l1_loss(pred, target[finite], weight, avg)
    return loss_cls, loss_bbox


def gt_tensors(
    targets: Sequence[GroundTruth], device=None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each sample's ground truth as (boxes (N, 9) float32, labels (N,) long)."""
    return [
        (
            torch.as_tensor(t.boxes, dtype=torch.float32, device=device),
            torch.as_tensor(t.labels, dtype=torch.long, device=device),
        )
        for t in targets
    ]


def detection_loss(
    all_logits: torch.Tensor, all_codes: torch.Tensor, targets: Sequence[GroundTruth],
    groups: int = 1, assigner: HungarianAssigner3D | None = None, code_weights=None,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """The loss parts (module doc) of every layer's logits (L, B, G*Q, K) and codes
    (L, B, G*Q, 10) against each sample's ground truth."""
    assigner = assigner or HungarianAssigner3D()
    weights = torch.tensor(CODE_WEIGHTS) if code_weights is None else code_weights
    gts = gt_tensors(targets, all_logits.device)
    layers, _, n, _ = all_logits.shape
    if n % groups:
        raise ValueError(f"{n} queries do not split into {groups} equal groups")
    q = n // groups
    parts: dict[str, torch.Tensor] = {name: 0 for name in loss_names(layers)}  # type: ignore[misc]
    for g in range(groups):
        sl = slice(g * q, (g + 1) * q)
        for lid in range(layers):
            cls, bbox = loss_single(all_logits[lid, :, sl], all_codes[lid, :, sl], gts,
                                    assigner, weights)  # fmt: skip
            prefix = "" if lid == layers - 1 else f"d{lid}."
            parts[f"{prefix}loss_cls"] = parts[f"{prefix}loss_cls"] + cls / groups
            parts[f"{prefix}loss_bbox"] = parts[f"{prefix}loss_bbox"] + bbox / groups
    return parts


def loss_names(layers: int) -> list[str]:
    """The parts' names in upstream's order: the final layer's, then ``d0.``, ``d1.``, ..."""
    names = ["loss_cls", "loss_bbox"]
    for lid in range(layers - 1):
        names += [f"d{lid}.loss_cls", f"d{lid}.loss_bbox"]
    return names
