"""A model's accuracy on a dataroot: the unsplit fp32 model over a split's samples in scene order
(the BEV history carried from frame to frame, reset at each scene), scored by the devkit's
evaluation over exactly those samples (:func:`common.datasets.accuracy.pooled_accuracy`), with a
bootstrap standard error over the samples. ``bevsplit score`` is its command."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.datasets.accuracy import Accuracy, FrameBoxes, pooled_accuracy
from common.datasets.ground_truth import ground_truth_with_attributes
from common.datasets.nuscenes import NuScenesSource
from common.perception.model import BEVHistory


@dataclass(frozen=True)
class Score:
    accuracy: Accuracy
    nds_standard_error: float | None
    samples: int
    dataroot: str
    split: str | None

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.accuracy.as_dict(),
            "nds_standard_error": self.nds_standard_error,
            "samples": self.samples,
            "dataroot": self.dataroot,
            "split": self.split,
        }


def score_model(
    model: Any,
    dataroot: str | Path,
    *,
    split: str | None = None,
    max_frames: int | None = None,
    bootstrap: int = 100,
    seed: int = 0,
) -> Score:
    """The model's NDS (and mAP, TP errors) on ``split`` of ``dataroot`` (see the module doc)."""
    src = NuScenesSource(dataroot, config=model.config, split=split, max_frames=max_frames)
    history = BEVHistory()
    frames: list[FrameBoxes] = []
    for f in src:
        dets = model(f.inputs, history=history)
        gt, attrs = ground_truth_with_attributes(src.nusc, f.sample_token)
        frames.append(FrameBoxes(f.sample_token, dets, gt, attrs))
    acc = pooled_accuracy(frames)
    rng = np.random.default_rng(seed)
    boots = [
        pooled_accuracy([frames[i] for i in rng.integers(len(frames), size=len(frames))]).nds
        for _ in range(bootstrap)
    ]
    se = float(np.std(boots, ddof=1)) if len(boots) > 1 else None
    return Score(acc, se, len(frames), str(dataroot), split)
