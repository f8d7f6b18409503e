"""Accuracy against ground truth over any set of frames, computed by the devkit's own evaluation.

The definition. Each frame contributes its detections and its ground truth, both in the ego frame
of the sample's LIDAR_TOP key frame. The accuracy over a set of frames (a run, or a window of it)
is nuScenes' detection evaluation over exactly those frames: the boxes are filtered as the devkit
filters them (each class's range from the ego, and ground truth without points dropped), then
``DetectionEval.evaluate`` itself (per class and distance threshold ``accumulate``, ``calc_ap``,
``calc_tp``; NDS = (5 mAP + sum of the five TP scores) / 10) runs on them. Matching is the devkit's:
per class, detections in descending score greedily take the nearest unmatched ground-truth centre
within 0.5, 1, 2 and 4 m, and only within their own sample; so a frame's matches do not depend on
the other frames, and the pooled evaluation of a run equals ``DetectionEval`` over its samples
(``tests/test_accuracy.py`` checks it against :func:`common.datasets.nds.evaluate_nds`). Frames are
in the ego frame, so nothing needs the dataroot's poses. Not reproduced: the devkit's filter of
bicycles and motorcycles parked in bicycle racks (the world has no racks).

A frame lost or late has no detections of its own: it enters with none (all its ground truth
missed) when ``late_as_empty`` is asked, as "accuracy in time" counts it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.datasets.nds import DEFAULT_CONFIG, bevformer_attribute
from common.perception.detections import CLASS_NAMES, Detections


@dataclass(frozen=True)
class FrameBoxes:
    """One frame's detections and ground truth (ego frame), and the ground truth's attributes."""

    sample_token: str
    detections: Detections
    ground_truth: Detections
    gt_attributes: tuple[str, ...]


@dataclass(frozen=True)
class Accuracy:
    nds: float
    mean_ap: float
    tp_errors: dict[str, float]
    frames: int
    predictions: int
    ground_truth: int

    def as_dict(self) -> dict:
        def clean(v):
            return None if v is None or not math.isfinite(v) else round(float(v), 6)

        return {
            "nds": clean(self.nds),
            "mean_ap": clean(self.mean_ap),
            "tp_errors": {k: clean(v) for k, v in self.tp_errors.items()},
            "frames": self.frames,
            "predictions": self.predictions,
            "ground_truth": self.ground_truth,
        }


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _boxes(token: str, d: Detections, attributes, ranges, *, is_gt: bool):
    from nuscenes.eval.detection.data_classes import DetectionBox

    out = []
    for i in range(len(d)):
        name = CLASS_NAMES[int(d.labels[i])]
        c = [float(x) for x in d.centers[i]]
        if math.hypot(c[0], c[1]) > ranges[name]:
            continue
        v = [float(x) for x in d.velocity[i]]
        attr = attributes[i] if is_gt else bevformer_attribute(name, math.hypot(*v))
        out.append(
            DetectionBox(
                sample_token=token, translation=c, size=[float(x) for x in d.sizes[i]],
                rotation=_quat(float(d.yaw[i])), velocity=v, ego_translation=c,
                num_pts=1 if is_gt else -1, detection_name=name,
                detection_score=-1.0 if is_gt else float(d.scores[i]), attribute_name=attr,
            )
        )  # fmt: skip
    return out


def pooled_accuracy(frames: Sequence[FrameBoxes], config: str = DEFAULT_CONFIG) -> Accuracy:
    """The devkit's detection evaluation over exactly ``frames`` (see the module doc)."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.evaluate import DetectionEval

    cfg = config_factory(config)
    gt, pred = EvalBoxes(), EvalBoxes()
    for f in frames:
        gt.add_boxes(
            f.sample_token,
            _boxes(f.sample_token, f.ground_truth, f.gt_attributes, cfg.class_range, is_gt=True),
        )
        pred.add_boxes(
            f.sample_token, _boxes(f.sample_token, f.detections, None, cfg.class_range, is_gt=False)
        )
    if not frames:
        raise ValueError("no frames to evaluate")
    ev = object.__new__(DetectionEval)  # the devkit's evaluate() on boxes already loaded
    ev.cfg, ev.gt_boxes, ev.pred_boxes, ev.verbose = cfg, gt, pred, False
    metrics, _ = DetectionEval.evaluate(ev)
    return Accuracy(
        nds=float(metrics.nd_score),
        mean_ap=float(metrics.mean_ap),
        tp_errors={k: float(v) for k, v in metrics.tp_errors.items()},
        frames=len(frames),
        predictions=len(pred.all),
        ground_truth=len(gt.all),
    )


def windows(times_s: Sequence[float], width_s: float) -> list[tuple[float, list[int]]]:
    """Consecutive windows of ``width_s`` over frame times: (window start, frame indices)."""
    if not times_s:
        return []
    t0 = float(min(times_s))
    buckets: dict[int, list[int]] = {}
    for i, t in enumerate(times_s):
        buckets.setdefault(int((float(t) - t0) // width_s), []).append(i)
    return [(t0 + k * width_s, idx) for k, idx in sorted(buckets.items())]


def empty_like(f: FrameBoxes) -> FrameBoxes:
    """The frame with no detections (a lost or late frame)."""
    return FrameBoxes(f.sample_token, Detections.empty(), f.ground_truth, f.gt_attributes)


def noisy(d: Detections, rng: np.random.Generator, sigma: float = 0.5) -> Detections:
    """``d`` with every centre moved by N(0, sigma) m and random scores (for tests and benches)."""
    return Detections(
        centers=d.centers + rng.normal(0, sigma, d.centers.shape),
        sizes=d.sizes * rng.uniform(0.9, 1.1, d.sizes.shape),
        yaw=d.yaw + rng.normal(0, 0.2, d.yaw.shape),
        velocity=d.velocity + rng.normal(0, 0.3, d.velocity.shape),
        scores=rng.uniform(0.1, 1.0, d.scores.shape),
        labels=d.labels.copy(),
    )


# --- a run's frames on disk (accuracy.jsonl) ------------------------------------------------------


def boxes_to_rows(d: Detections) -> list[list[float]]:
    """Boxes as rows ``x, y, z, w, l, h, yaw, vx, vy, score, label`` (rounded for the file)."""
    return [
        [*(round(float(v), 3) for v in (*d.centers[i], *d.sizes[i], d.yaw[i], *d.velocity[i])),
         round(float(d.scores[i]), 4), int(d.labels[i])]
        for i in range(len(d))
    ]  # fmt: skip


def rows_to_boxes(rows) -> Detections:
    """The inverse of :func:`boxes_to_rows` (``ValueError`` on a malformed row)."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 11) if len(rows) else np.zeros((0, 11))
    if not np.all(np.isfinite(a)):
        raise ValueError("a box row holds a non-finite value")
    labels = a[:, 10].astype(np.int64)
    if len(labels) and (
        labels.min() < 0 or labels.max() >= len(CLASS_NAMES) or np.any(a[:, 3:6] <= 0)
    ):
        raise ValueError("a box row has a bad label or size")
    return Detections(
        centers=a[:, 0:3], sizes=a[:, 3:6], yaw=a[:, 6], velocity=a[:, 7:9], scores=a[:, 9],
        labels=labels,
    )  # fmt: skip


def frame_line(seq: int, capture_time: float, config: str, in_time: bool, delivered: bool,
               frame: FrameBoxes) -> dict:  # fmt: skip
    """One line of ``accuracy.jsonl``: what arrived for a frame and its sample's ground truth."""
    return {
        "seq": seq,
        "capture_time": capture_time,
        "config": config,
        "sample_token": frame.sample_token,
        "delivered": delivered,
        "in_time": in_time,
        "detections": boxes_to_rows(frame.detections),
        "ground_truth": boxes_to_rows(frame.ground_truth),
        "gt_attributes": list(frame.gt_attributes),
    }


def line_frame(line: dict) -> FrameBoxes:
    return FrameBoxes(
        str(line["sample_token"]),
        rows_to_boxes(line["detections"]),
        rows_to_boxes(line["ground_truth"]),
        tuple(str(a) for a in line["gt_attributes"]),
    )


DEFINITION = (
    "NDS on the frames' own samples by nuscenes-devkit's DetectionEval (detection_cvpr_2019) over "
    "exactly the frames counted: 'delivered' scores the detections of the CPMs that came back; "
    "'in_time' scores every frame, with no detections for a frame lost or later than lat_max"
)


def run_accuracy(lines: Sequence[dict], window_s: float = 10.0) -> dict:
    """A run's accuracy against ground truth: over the delivered frames, in time over all frames,
    and in time per window of ``window_s`` seconds (see :data:`DEFINITION`)."""
    frames = [line_frame(x) for x in lines]
    if not frames:
        return {"frames": 0, "definition": DEFINITION}
    delivered = [f for f, x in zip(frames, lines, strict=True) if x["delivered"]]
    in_time = [f if x["in_time"] else empty_like(f) for f, x in zip(frames, lines, strict=True)]
    out: dict = {
        "definition": DEFINITION,
        "frames": len(frames),
        "delivered_frames": len(delivered),
    }
    out["delivered"] = pooled_accuracy(delivered).as_dict() if delivered else None
    out["in_time"] = pooled_accuracy(in_time).as_dict()
    times = [float(x["capture_time"]) for x in lines]
    out["windows"] = [
        {"start_s": round(t0 - times[0], 3), "frames": len(idx),
         "nds_in_time": pooled_accuracy([in_time[i] for i in idx]).as_dict()["nds"]}
        for t0, idx in windows(times, window_s)
    ]  # fmt: skip
    out["window_s"] = window_s
    return out
