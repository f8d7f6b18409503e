"""Each class's shape fills its annotated box: the box is the shape's tight box, and the shape
reaches the box's four vertical edges, so the box's projected sides are the shape's in any view
(tests/test_world.py checks the rendered masks against the boxes)."""

from __future__ import annotations

import numpy as np
import pytest

from common.world.agents import CLASSES, draw_size
from common.world.shapes import agent_mesh

CASES = [
    (name, rider, seed)
    for name in CLASSES
    for rider in ((True, False) if name in ("bicycle", "motorcycle") else (True,))
    for seed in range(4)
]


def _vertices(name: str, rider: bool, seed: int):
    spec = CLASSES[name]
    size = spec.mean_wlh if seed == 0 else draw_size(spec, np.random.default_rng(seed))
    colour = spec.palette[seed % len(spec.palette)]
    mesh = agent_mesh(name, size, colour, rider=rider, seed=seed)
    return size, np.concatenate(mesh.pos).astype(np.float64)


@pytest.mark.parametrize(("name", "rider", "seed"), CASES)
def test_the_box_is_the_shapes_tight_box(name, rider, seed):
    (w, ln, h), p = _vertices(name, rider, seed)
    np.testing.assert_allclose(p.min(0), [-ln / 2, -w / 2, 0.0], atol=0.005)
    np.testing.assert_allclose(p.max(0), [ln / 2, w / 2, h], atol=0.005)


THIN = [c for c in CASES if c[0] in ("pedestrian", "bicycle", "motorcycle", "traffic_cone")]


@pytest.mark.parametrize(("name", "rider", "seed"), THIN)
def test_the_shape_reaches_the_boxs_vertical_edges(name, rider, seed):
    """The box's side in the image comes from one of its vertical edges, at whatever height; a
    shape that stops short of an edge leaves the box wider than the mask (a pedestrian's arms
    and shoes, a cycle's handlebar and carrier reach them)."""
    (w, ln, _h), p = _vertices(name, rider, seed)
    for cx in (-ln / 2, ln / 2):
        for cy in (-w / 2, w / 2):
            gap = np.hypot(p[:, 0] - cx, p[:, 1] - cy).min()
            assert gap < 0.01, (cx, cy, gap)
