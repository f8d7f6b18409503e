"""Detections.where: a subset of boxes by a mask, every column alike."""

from __future__ import annotations

import numpy as np
import pytest

from common.perception.detections import Detections


def _boxes(n: int) -> Detections:
    rng = np.random.default_rng(0)
    return Detections(
        centers=rng.normal(size=(n, 3)), sizes=rng.uniform(1, 3, (n, 3)), yaw=rng.normal(size=n),
        velocity=rng.normal(size=(n, 2)), scores=rng.uniform(size=n),
        labels=rng.integers(0, 10, n).astype(np.int64),
    )  # fmt: skip


def test_where_keeps_the_masked_boxes_in_order_in_every_column():
    d = _boxes(20)
    keep = d.scores >= 0.5
    got = d.where(keep)
    assert len(got) == int(keep.sum()) > 0
    for name in ("centers", "sizes", "yaw", "velocity", "scores", "labels"):
        np.testing.assert_array_equal(getattr(got, name), getattr(d, name)[keep])
    assert len(d.where(np.zeros(20, bool))) == 0


def test_where_refuses_a_mask_of_another_length():
    with pytest.raises(ValueError, match="mask"):
        _boxes(5).where(np.ones(4, bool))
