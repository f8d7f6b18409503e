"""The vehicle's accuracy against ground truth, frame by frame (a driver-side recorder).

For a frame of a source with annotations (the rendered world, nuScenes), the CPM the cloud
returned is decoded back to the ego frame and written with its sample's ground truth to
``accuracy.jsonl``; :func:`common.datasets.accuracy.run_accuracy` scores the run from that file
(``summary.json``'s ``accuracy_vs_ground_truth``), and :meth:`AccuracyRecorder.window_nds` the last
frames for the progress line. The definition is :data:`common.datasets.accuracy.DEFINITION`.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any

from common.datasets.accuracy import (
    FrameBoxes,
    empty_like,
    frame_line,
    pooled_accuracy,
    run_accuracy,
)
from common.datasets.ground_truth import ground_truth_with_attributes
from common.datasets.metric_names import GROUND_TRUTH_NDS, NUSCENES_NDS, WORLD_NDS
from common.perception.cpm.decoder import decode_cpm, merge_segments
from common.perception.detections import Detections

WINDOW_FRAMES = 20
MIN_WINDOW_FRAMES = 5


def cpm_detections(segments) -> Detections | None:
    """The boxes of a CPM's segments in the sender's ego frame (None when they do not decode)."""
    try:
        parts = [decode_cpm(s) for s in segments]
        return (merge_segments(parts) if len(parts) > 1 else parts[0]).detections
    except (ValueError, IndexError):
        return None


def metric_name(dataroot: Path) -> str:
    """What the accuracy is called: NDS on the bevsplit world, or NDS on that nuScenes version."""
    from common.world.build import read_world_info

    info = read_world_info(dataroot)
    if info is not None:
        return f"{WORLD_NDS} (seed {info.get('seed')})"
    return f"{NUSCENES_NDS} ({Path(dataroot).name})"


def short_name(metric: str) -> str:
    """A metric's name without its parenthesis (``NDS on the bevsplit world``): the progress
    line's, short enough to stay beside the counts."""
    return metric.split(" (")[0]


class AccuracyRecorder:
    def __init__(self, nusc: Any, out: Path, dataroot: Path | None = None) -> None:
        self.nusc = nusc
        self.dataroot = dataroot
        self.metric = metric_name(dataroot) if dataroot is not None else GROUND_TRUTH_NDS
        self.path = out / "accuracy.jsonl"
        self._file = self.path.open("w")
        self._gt: dict[str, tuple] = {}
        self._window: deque[FrameBoxes] = deque(maxlen=WINDOW_FRAMES)

    def _truth(self, token: str) -> tuple:
        if token not in self._gt:  # the dataset is finite: one entry per sample looped over
            self._gt[token] = ground_truth_with_attributes(self.nusc, token)
        return self._gt[token]

    def add(self, r: Any, token: str | None) -> None:
        """Record frame result ``r`` (a :class:`vehicle.controller.FrameResult`) of sample ``token``."""
        if token is None:
            return
        gt, attrs = self._truth(token)
        dets = cpm_detections(r.cpm) if r.cpm else None
        delivered = dets is not None and not r.lost
        in_time = delivered and not r.violation and not r.late
        frame = FrameBoxes(token, dets if dets is not None else Detections.empty(), gt, attrs)
        line = frame_line(r.seq, r.capture_time, r.config, in_time, delivered, frame)
        self._file.write(json.dumps(line) + "\n")
        self._file.flush()
        self._window.append(frame if in_time else empty_like(frame))

    def window_nds(self) -> float | None:
        """In-time NDS over the last :data:`WINDOW_FRAMES` frames (None before 5)."""
        if len(self._window) < MIN_WINDOW_FRAMES:
            return None
        return pooled_accuracy(list(self._window)).nds

    def summary(self, window_s: float = 10.0) -> dict:
        self._file.flush()
        with self.path.open() as f:
            out = run_accuracy([json.loads(x) for x in f if x.strip()], window_s)
        return {"metric": self.metric, **out}

    def close(self) -> None:
        self._file.close()
