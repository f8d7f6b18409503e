"""A box's corners and edges, defined once (common/perception/detections.py) for the run's
pictures (common/reports/frames.py) and the world's visibility (common/world/visibility.py)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from common.perception.detections import BOX_CORNER_SIGNS, BOX_EDGES, Detections
from common.reports.frames import corners
from common.world.visibility import box_corners


def test_the_edges_are_a_cuboids():
    signs = BOX_CORNER_SIGNS.T  # (8, 3)
    assert len(set(map(tuple, signs))) == 8 and len(set(BOX_EDGES)) == 12
    assert Counter(i for e in BOX_EDGES for i in e) == dict.fromkeys(range(8), 3)
    for a, b in BOX_EDGES:  # an edge joins corners that differ along one axis only
        assert int(np.sum(signs[a] != signs[b])) == 1, (a, b)
    assert (signs[:4, 2] == -1).all() and (signs[4:, 2] == 1).all()  # bottom four, then top


def test_the_pictures_and_the_world_put_a_boxs_corners_alike():
    rng = np.random.default_rng(3)
    n = 5
    d = Detections(
        centers=rng.normal(size=(n, 3)) * 10, sizes=rng.uniform(0.5, 4, size=(n, 3)),
        yaw=rng.uniform(-3, 3, size=n), velocity=np.zeros((n, 2)), scores=np.ones(n),
        labels=np.zeros(n, dtype=np.int64),
    )  # fmt: skip
    drawn = corners(d)
    for i in range(n):
        c = box_corners(d.centers[i], tuple(d.sizes[i]), float(d.yaw[i]))
        np.testing.assert_allclose(drawn[i], c, rtol=0, atol=1e-12)
    front = drawn[0, 0] - d.centers[0]  # corner 0: the front left, half a length ahead
    heading = np.array([np.cos(d.yaw[0]), np.sin(d.yaw[0]), 0.0])
    assert np.isclose(front @ heading, d.sizes[0, 1] / 2)
