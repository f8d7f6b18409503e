"""One-to-one matching of predictions to ground truth: BEVFormer's ``HungarianAssigner3D``.

The cost of giving query ``i`` ground-truth box ``j`` is, as ``bevformer_tiny.py``'s
``train_cfg`` sets it, the focal classification cost (``FocalLossCost``, weight 2.0) plus the L1
distance between the query's box code and the normalised ground-truth code over the first eight
code entries (``BBox3DL1Cost``, weight 0.25; centre in metres, log sizes, sin/cos of the yaw; the
velocity is not matched); the IoU cost has weight 0. ``scipy.optimize.linear_sum_assignment``
minimises the total; unmatched queries are background.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
CLS_COST_WEIGHT = 2.0
REG_COST_WEIGHT = 0.25
MATCHED_CODE = 8  # cx, cy, log w, log l, cz, log h, sin, cos


class NonFiniteError(ArithmeticError):
    """A loss, a matching cost or a gradient is NaN or infinite (``what`` says which)."""

    def __init__(self, what: str) -> None:
        super().__init__(f"{what} is not finite")
        self.what = what


def normalize_bbox(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 9) ``x, y, z, w, l, h, yaw, vx, vy`` -> (..., 10) the head's code
    ``x, y, log w, log l, z, log h, sin yaw, cos yaw, vx, vy`` (upstream's ``normalize_bbox``)."""
    x, y, z = boxes[..., 0:1], boxes[..., 1:2], boxes[..., 2:3]
    size = boxes[..., 3:6].log()
    yaw = boxes[..., 6:7]
    return torch.cat(
        [x, y, size[..., 0:2], z, size[..., 2:3], yaw.sin(), yaw.cos(), boxes[..., 7:9]], -1
    )


def focal_cost(
    logits: torch.Tensor, labels: torch.Tensor, alpha: float = FOCAL_ALPHA,
    gamma: float = FOCAL_GAMMA, eps: float = 1e-12,
) -> torch.Tensor:  # fmt: skip
    """(Q, K) logits, (N,) labels -> (Q, N): the focal loss of calling query i class labels[j]
    minus that of calling it background for that class (mmdet's ``FocalLossCost``)."""
    p = logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, labels] - neg[:, labels]


def l1_cost(codes: torch.Tensor, gt_codes: torch.Tensor) -> torch.Tensor:
    """(Q, 10) predicted codes, (N, 10) ground-truth codes -> (Q, N) L1 over the matched part."""
    return torch.cdist(codes[:, :MATCHED_CODE], gt_codes[:, :MATCHED_CODE], p=1)


@dataclass(frozen=True)
class Assignment:
    """Matched pairs: ``queries[k]`` is given ground-truth box ``gts[k]``; the others are
    background. ``num_queries`` and ``num_gts`` are the problem's sizes."""

    queries: torch.Tensor  # (M,) long, ascending
    gts: torch.Tensor  # (M,) long
    num_queries: int
    num_gts: int

    def labels(self, gt_labels: torch.Tensor, background: int) -> torch.Tensor:
        """(Q,) the class each query is trained towards; ``background`` where unmatched."""
        out = torch.full((self.num_queries,), background, dtype=torch.long)
        out[self.queries] = gt_labels[self.gts]
        return out


def hungarian(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the minimum-cost one-to-one matching of a (Q, N) cost matrix."""
    return linear_sum_assignment(cost.detach().cpu().double().numpy())


@dataclass(frozen=True)
class HungarianAssigner3D:
    cls_weight: float = CLS_COST_WEIGHT
    reg_weight: float = REG_COST_WEIGHT

    def cost(self, logits, codes, gt_boxes, gt_labels) -> torch.Tensor:
        """(Q, N) matching cost of one sample's predictions (logits (Q, K), codes (Q, 10))
        against its ground truth (boxes (N, 9), labels (N,))."""
        cls = focal_cost(logits, gt_labels) * self.cls_weight
        reg = l1_cost(codes, normalize_bbox(gt_boxes)) * self.reg_weight
        return cls + reg

    def assign(self, logits, codes, gt_boxes, gt_labels) -> Assignment:
        q, n = logits.shape[0], gt_boxes.shape[0]
        if n == 0 or q == 0:
            empty = torch.zeros(0, dtype=torch.long)
            return Assignment(empty, empty, q, n)
        with torch.no_grad():
            cost = self.cost(logits, codes, gt_boxes, gt_labels)
        if not torch.isfinite(cost).all():
            raise NonFiniteError("the matching cost")
        rows, cols = hungarian(cost)
        order = np.argsort(rows)
        return Assignment(
            torch.from_numpy(rows[order]).long(), torch.from_numpy(cols[order]).long(), q, n
        )
