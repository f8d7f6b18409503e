"""The training loss and the assignment against the literal port of the official code
(``tests/reference/bevformer_loss.py``) and against brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference.bevformer_loss import (
    BEVFormerHeadLoss,
    BEVFormerHeadLoss_GroupDETR,
    LiDARInstance3DBoxes,
)
from reference.bevformer_loss import HungarianAssigner3D as RefAssigner
from scipy.optimize import linear_sum_assignment

from common.perception.model.configs import PC_RANGE
from common.perception.training.assigner import HungarianAssigner3D, NonFiniteError
from common.perception.training.data import GroundTruth
from common.perception.training.losses import detection_loss, loss_names

K = 10


def _predictions(gen, layers: int, b: int, q: int):
    """Logits (L, B, Q, K) and codes (L, B, Q, 10) in the ranges the head produces."""
    logits = torch.randn(layers, b, q, K, generator=gen) * 2 - 2
    centre = (torch.rand(layers, b, q, 2, generator=gen) - 0.5) * 60
    z = torch.rand(layers, b, q, 1, generator=gen) * 4 - 3
    logsize = torch.randn(layers, b, q, 3, generator=gen) * 0.5 + 0.6
    sincos = torch.randn(layers, b, q, 2, generator=gen)
    vel = torch.randn(layers, b, q, 2, generator=gen) * 3
    codes = torch.cat([centre, logsize[..., :2], z, logsize[..., 2:], sincos, vel], -1)
    return logits, codes


def _ground_truth(gen, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 9) gravity-centre boxes and (N,) labels, float32."""
    centre = (torch.rand(n, 2, generator=gen) - 0.5) * 60
    z = torch.rand(n, 1, generator=gen) * 2 - 1.5
    size = torch.rand(n, 3, generator=gen) * 4 + 0.3
    yaw = (torch.rand(n, 1, generator=gen) - 0.5) * 2 * math.pi
    vel = torch.randn(n, 2, generator=gen) * 3
    boxes = torch.cat([centre, z, size, yaw, vel], -1)
    labels = torch.randint(0, K, (n,), generator=gen)
    return boxes, labels


def _reference(groups: int, q: int):
    if groups == 1:
        return BEVFormerHeadLoss(num_classes=K, pc_range=list(PC_RANGE))
    return BEVFormerHeadLoss_GroupDETR(
        num_classes=K, pc_range=list(PC_RANGE), group_detr=groups, num_query=q
    )


@pytest.mark.parametrize(("groups", "layers", "counts"), [(1, 3, (7, 3)), (2, 2, (5, 9)),
                                                          (3, 1, (4,))])  # fmt: skip
def test_loss_equals_the_official_loss(groups, layers, counts):
    gen = torch.Generator().manual_seed(groups * 10 + layers)
    q = 12
    logits, codes = _predictions(gen, layers, len(counts), groups * q)
    gts = [_ground_truth(gen, n) for n in counts]
    ours = detection_loss(
        logits, codes, [GroundTruth(b.double().numpy(), lab.numpy()) for b, lab in gts], groups
    )
    # upstream takes mmdet3d boxes: the bottom centre, from which it recomputes the gravity centre
    bottoms = []
    for boxes, _ in gts:
        bottom = boxes.clone()
        bottom[:, 2] = boxes[:, 2] - boxes[:, 5] * 0.5
        bottoms.append(LiDARInstance3DBoxes(bottom))
    preds = {"all_cls_scores": logits, "all_bbox_preds": codes, "enc_cls_scores": None,
             "enc_bbox_preds": None}  # fmt: skip
    want = _reference(groups, q).loss(bottoms, [lab for _, lab in gts], preds)
    assert list(ours) == loss_names(layers)
    assert set(ours) == set(want)
    for name, value in want.items():
        print(name, float(ours[name]), float(value))
        assert abs(float(ours[name]) - float(value)) < 1e-5, name
        assert float(value) > 0.01  # not a degenerate case


def test_loss_has_gradients_for_the_matched_and_all_logits():
    gen = torch.Generator().manual_seed(1)
    logits, codes = _predictions(gen, 2, 1, 8)
    logits.requires_grad_(True)
    codes.requires_grad_(True)
    boxes, labels = _ground_truth(gen, 3)
    parts = detection_loss(logits, codes, [GroundTruth(boxes.double().numpy(), labels.numpy())])
    sum(parts.values()).backward()
    assert (logits.grad.abs() > 0).all()  # focal loss on every query and class
    moved = (codes.grad.abs().sum(-1) > 0).sum(-1)  # (L, B): queries with a box gradient
    assert moved.tolist() == [[3], [3]]  # exactly the matched ones, per layer


def test_a_sample_without_boxes_is_all_background():
    gen = torch.Generator().manual_seed(2)
    logits, codes = _predictions(gen, 1, 1, 6)
    parts = detection_loss(logits, codes, [GroundTruth(np.zeros((0, 9)), np.zeros(0))])
    assert float(parts["loss_bbox"]) == 0.0
    p = logits.sigmoid()
    want = 2.0 * ((1 - 0.25) * p.pow(2) * -torch.log(1 - p)).sum()  # background focal loss
    assert float(parts["loss_cls"]) == pytest.approx(float(want), rel=1e-5)


def _cost_case(seed: int, q: int, n: int):
    gen = torch.Generator().manual_seed(seed)
    logits, codes = _predictions(gen, 1, 1, q)
    boxes, labels = _ground_truth(gen, n)
    return logits[0, 0], codes[0, 0], boxes, labels


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), q=st.integers(1, 30), n=st.integers(1, 12))
def test_assignment_equals_linear_sum_assignment(seed, q, n):
    logits, codes, boxes, labels = _cost_case(seed, q, n)
    assigner = HungarianAssigner3D()
    a = assigner.assign(logits, codes, boxes, labels)
    # the cost as the official assigner builds it, solved by scipy directly
    ref = RefAssigner(
        cls_cost=dict(type="FocalLossCost", weight=2.0),
        reg_cost=dict(type="BBox3DL1Cost", weight=0.25),
        pc_range=list(PC_RANGE),
    )
    cost = ref.cls_cost(logits, labels) + ref.reg_cost(
        codes[:, :8], torch.cat([boxes[:, :2], boxes[:, 3:5].log(), boxes[:, 2:3],
                                 boxes[:, 5:6].log(), boxes[:, 6:7].sin(), boxes[:, 6:7].cos()], -1)
    )  # fmt: skip
    rows, cols = linear_sum_assignment(cost.numpy())
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == list(
        zip(a.queries.tolist(), a.gts.tolist(), strict=True)
    )
    assert len(a.queries) == min(q, n) and len(set(a.gts.tolist())) == len(a.gts)
    labels_q = a.labels(labels, K)
    assert (labels_q == K).sum() == q - min(q, n)
    # and the official assigner's own result is the same
    res = ref.assign(codes, logits, boxes, labels)
    matched = torch.nonzero(res.gt_inds > 0).squeeze(-1)
    assert matched.tolist() == a.queries.tolist()
    assert (res.gt_inds[matched] - 1).tolist() == a.gts.tolist()


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), q=st.integers(1, 6), n=st.integers(1, 4))
def test_assignment_is_the_cheapest_by_brute_force(seed, q, n):
    logits, codes, boxes, labels = _cost_case(seed, q, n)
    assigner = HungarianAssigner3D()
    cost = assigner.cost(logits, codes, boxes, labels).double()
    a = assigner.assign(logits, codes, boxes, labels)
    got = float(cost[a.queries, a.gts].sum())
    m = min(q, n)
    best = min(
        sum(float(cost[r, c]) for r, c in zip(rows, cols, strict=True))
        for rows in itertools.permutations(range(q), m)
        for cols in itertools.combinations(range(n), m)
    )
    assert got == pytest.approx(best, abs=1e-9)


def test_a_non_finite_cost_is_named():
    logits, codes, boxes, labels = _cost_case(0, 5, 2)
    codes[1, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="matching cost"):
        HungarianAssigner3D().assign(logits, codes, boxes, labels)
