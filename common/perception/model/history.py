"""Temporal state of one vehicle's cloud-side model: the previous BEV and the pose it was taken at.

Owned by whoever runs the cloud part (one per vehicle), passed to ``run_cloud(..., history=h)``.
It follows BEVFormer's test-time logic (``BEVFormer.forward_test``): the previous BEV is dropped
when the scene token changes (and here also when the time gap exceeds ``max_gap_s``, goes backwards,
or the BEV shape does not fit); otherwise the CAN-bus translation and yaw (degrees) given to the
model become deltas against the previous frame. Without a previous BEV both deltas are zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from common.perception.model.inputs import FrameMeta


@dataclass
class BEVHistory:
    max_gap_s: float = 2.0  # nuScenes key frames are 0.5 s apart; a few misses are tolerated
    prev_bev: torch.Tensor | None = None  # (H*W, C) float32
    scene_token: str | None = None
    timestamp: float | None = None
    prev_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    prev_angle: float = 0.0
    resets: int = 0

    def reset(self) -> None:
        if self.prev_bev is not None:
            self.resets += 1
        self.prev_bev = None

    def prior(self, meta: FrameMeta, bev_shape: tuple[int, int]):
        """(previous BEV or None, the CAN bus with deltas) for this frame; resets if stale."""
        if self.prev_bev is not None and (
            meta.scene_token != self.scene_token
            or self.timestamp is None
            or not 0.0 < meta.timestamp - self.timestamp <= self.max_gap_s
            or tuple(self.prev_bev.shape) != tuple(bev_shape)
        ):
            self.reset()
        return self.prev_bev, relative_can_bus(meta, self if self.prev_bev is not None else None)

    def update(self, meta: FrameMeta, bev: torch.Tensor) -> None:
        self.prev_bev = bev.detach().to(torch.float32).clone()
        self.scene_token = meta.scene_token
        self.timestamp = meta.timestamp
        self.prev_pos = meta.can_bus[:3].copy()
        self.prev_angle = float(meta.can_bus[-1])


def relative_can_bus(meta: FrameMeta, history: BEVHistory | None) -> np.ndarray:
    can_bus = meta.can_bus.copy()
    if history is None:
        can_bus[:3] = 0.0
        can_bus[-1] = 0.0
    else:
        can_bus[:3] -= history.prev_pos
        can_bus[-1] -= history.prev_angle
    return can_bus
