"""Accuracy against ground truth over a set of frames equals the devkit's DetectionEval over the
same samples (``common.datasets.accuracy``)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("nuscenes")
pytest.importorskip("panda3d")

from common.datasets.accuracy import FrameBoxes, empty_like, noisy, pooled_accuracy, windows
from common.datasets.ground_truth import ground_truth_with_attributes
from common.datasets.nds import evaluate_nds, load_nuscenes
from common.world.build import WorldOptions, render_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("acc") / "root"
    render_world(
        WorldOptions(
            out=out, scenes=2, samples_per_scene=6, seed=21, image_size=(64, 112), workers=2
        )
    )
    nusc = load_nuscenes(out, "v1.0-world")
    frames = []
    for s in nusc.sample:
        gt, attrs = ground_truth_with_attributes(nusc, s["token"])
        frames.append(FrameBoxes(s["token"], gt, gt, attrs))
    return nusc, frames


@pytest.mark.parametrize("sigma", [0.0, 0.4, 1.2])
def test_pooled_accuracy_equals_detection_eval(world, sigma):
    nusc, frames = world
    rng = np.random.default_rng(3)
    frames = [FrameBoxes(f.sample_token, noisy(f.ground_truth, rng, sigma) if sigma else f.ground_truth,
                         f.ground_truth, f.gt_attributes) for f in frames]  # fmt: skip
    ours = pooled_accuracy(frames)
    devkit = evaluate_nds(nusc, {f.sample_token: f.detections for f in frames})
    assert ours.nds == pytest.approx(devkit.nds, abs=1e-9)
    assert ours.mean_ap == pytest.approx(devkit.mean_ap, abs=1e-9)
    for k, v in devkit.tp_errors.items():
        assert ours.tp_errors[k] == pytest.approx(v, abs=1e-9, nan_ok=True)
    if sigma == 0.0:  # the ground truth itself (attributes by BEVFormer's rule) scores 1
        assert ours.mean_ap == pytest.approx(1.0) and ours.nds == pytest.approx(1.0)


def test_a_lost_frame_counts_as_no_detections(world):
    _, frames = world
    full = pooled_accuracy(frames)
    half = pooled_accuracy([empty_like(f) if i % 2 else f for i, f in enumerate(frames)])
    assert half.mean_ap < full.mean_ap
    assert half.ground_truth == full.ground_truth


def test_windows_cover_every_frame_once():
    w = windows([0.0, 0.5, 1.0, 9.9, 10.0, 25.0], 10.0)
    assert [idx for _, idx in w] == [[0, 1, 2, 3], [4], [5]]
    assert w[0][0] == 0.0 and w[1][0] == 10.0
