"""NDS: the nuScenes detection score, computed by nuscenes-devkit's detection evaluation.

This module is the only place in bevsplit that produces a number called NDS. It takes the
model's per-sample :class:`~common.perception.detections.Detections`, turns them into the nuScenes result
format (global frame, class names, BEVFormer's default attributes), writes the results JSON the
devkit reads, and runs ``nuscenes.eval.detection.evaluate.DetectionEval`` with one of the configs the
devkit ships (``detection_cvpr_2019`` by default, the one BEVFormer reports).

Frames. The model returns boxes in the ego frame of the sample's LIDAR_TOP key frame (the model
maps its BEV/LiDAR-frame boxes through ``FrameMeta.lidar2ego``): x forward, y left, z up. A box
goes to the nuScenes global frame with that sample data's ego pose, exactly as BEVFormer's
``lidar_nusc_box_to_global`` does after its lidar-to-ego step::

    centre_global   = R_ego2global @ centre_ego + t_ego2global
    heading_global  = q_ego2global * q_z(yaw)          (quaternion product)
    velocity_global = (R_ego2global @ [vx, vy, 0])[:2]

Boxes given in the LiDAR frame (``frame="lidar"``) first go through the LIDAR_TOP calibration
(``calibrated_sensor``). Sizes stay (w, l, h); ``yaw`` is the heading of the length axis, which is
the x axis of the devkit's box frame, so the rotation is a plain rotation about z by ``yaw``.

Attributes. BEVFormer (mmdet3d's ``NuScenesDataset._format_bbox``) assigns attributes from the
class and the speed: above 0.2 m/s cars, trucks, buses, trailers and construction vehicles are
``vehicle.moving`` and bicycles and motorcycles ``cycle.with_rider``; at or below it pedestrians are
``pedestrian.standing`` and buses ``vehicle.stopped``; everything else takes the class's default
(:data:`DEFAULT_ATTRIBUTE`). :func:`bevformer_attribute` reproduces that rule.

Which samples. :func:`evaluate_nds` scores exactly the samples it is given (ground truth of those
samples only, through the devkit's ``load_gt_of_sample_tokens``), so a profile over N frames gets
the NDS of those N frames. Passing ``eval_set`` (for example ``"val"`` or ``"mini_val"``) instead
runs the devkit's own ``DetectionEval`` on that split unchanged (a devkit split, or a custom one of
``<dataroot>/<version>/splits.json`` such as the rendered world's ``world_val``), and then
detections must be given for every sample of the split (an empty :meth:`Detections.empty` for a sample without boxes).

The devkit is an optional dependency (``bash scripts/install-nuscenes.sh .venv``); this module imports
without it and raises :class:`NuScenesDevkitMissing` when an evaluation needs it.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

import numpy as np

from common.datasets.splits import UnknownSplit, scenes_of_split
from common.perception.detections import CLASS_NAMES, Detections

DEFAULT_CONFIG = "detection_cvpr_2019"
MOVING_SPEED = 0.2  # m/s: BEVFormer's threshold between the moving and the stationary attributes
TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked",
    "pedestrian": "pedestrian.moving",
    "trailer": "vehicle.parked",
    "truck": "vehicle.parked",
    "bus": "vehicle.moving",
    "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked",
    "bicycle": "cycle.without_rider",
    "barrier": "",
    "traffic_cone": "",
}
_VEHICLES = frozenset({"car", "construction_vehicle", "bus", "truck", "trailer"})
_CYCLES = frozenset({"bicycle", "motorcycle"})
META = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}


class NuScenesDevkitMissing(ImportError):
    """nuscenes-devkit is not installed; the message says how to install it."""

    def __init__(self, what: str) -> None:
        super().__init__(
            f"{what} needs nuscenes-devkit, which is not installed; install it with "
            "`bash scripts/install-nuscenes.sh .venv` (keeps numpy 2; see README)"
        )


class NdsInputError(ValueError):
    """Detections or options that cannot be evaluated (names the sample and what is wrong)."""


def devkit_version() -> str | None:
    """The installed nuscenes-devkit version, or None when it is absent."""
    try:
        return metadata.version("nuscenes-devkit")
    except metadata.PackageNotFoundError:
        return None


def bevformer_attribute(name: str, speed: float) -> str:
    """The attribute BEVFormer's output formatting gives a box of class ``name`` at ``speed`` m/s."""
    if name not in DEFAULT_ATTRIBUTE:
        raise NdsInputError(f"unknown detection class {name!r}")
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
    else:
        if name == "pedestrian":
            return "pedestrian.standing"
        if name == "bus":
            return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]


# --- pure geometry (no devkit) ----------------------------------------------------------------


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class RigidTransform:
    """A rotation (unit quaternion w, x, y, z) and a translation, metres."""

    rotation: np.ndarray  # (4,)
    translation: np.ndarray  # (3,)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> RigidTransform:
        """From a nuScenes ``ego_pose`` or ``calibrated_sensor`` record."""
        q = np.asarray(record["rotation"], dtype=np.float64)
        return cls(
            rotation=q / np.linalg.norm(q), translation=np.asarray(record["translation"], float)
        )

    def then(self, outer: RigidTransform) -> RigidTransform:
        """``outer`` applied after ``self`` (e.g. lidar->ego then ego->global)."""
        r_outer = _quat_matrix(outer.rotation)
        return RigidTransform(
            rotation=_quat_mul(outer.rotation, self.rotation),
            translation=r_outer @ self.translation + outer.translation,
        )


def to_global_boxes(
    sample_token: str, dets: Detections, to_global: RigidTransform
) -> list[dict[str, Any]]:
    """``dets`` (in the frame ``to_global`` maps from) as nuScenes result records of one sample."""
    rot = _quat_matrix(to_global.rotation)
    centers = np.asarray(dets.centers, np.float64) @ rot.T + to_global.translation
    vel3 = np.zeros((len(dets), 3))
    vel3[:, :2] = dets.velocity
    vel = (vel3 @ rot.T)[:, :2]
    out = []
    for i in range(len(dets)):
        name = CLASS_NAMES[int(dets.labels[i])]
        yaw = float(dets.yaw[i])
        q = _quat_mul(
            to_global.rotation, np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        )
        speed = float(np.hypot(vel[i, 0], vel[i, 1]))
        out.append(
            {
                "sample_token": sample_token,
                "translation": centers[i].tolist(),
                "size": [float(v) for v in dets.sizes[i]],
                "rotation": q.tolist(),
                "velocity": vel[i].tolist(),
                "detection_name": name,
                "detection_score": float(dets.scores[i]),
                "attribute_name": bevformer_attribute(name, speed),
            }
        )
    return out


def _check_detections(token: str, dets: Detections, max_boxes: int) -> None:
    if not isinstance(dets, Detections):
        raise NdsInputError(f"sample {token}: expected Detections, got {type(dets).__name__}")
    if len(dets) > max_boxes:
        raise NdsInputError(
            f"sample {token}: {len(dets)} boxes, the devkit allows at most {max_boxes} per sample"
        )
    for name in ("centers", "sizes", "yaw", "velocity", "scores"):
        if not np.all(np.isfinite(getattr(dets, name))):
            raise NdsInputError(f"sample {token}: {name} contains a non-finite value")
    if np.any(np.asarray(dets.sizes) <= 0):
        raise NdsInputError(f"sample {token}: box sizes must be positive")
    labels = np.asarray(dets.labels)
    if len(labels) and (labels.min() < 0 or labels.max() >= len(CLASS_NAMES)):
        raise NdsInputError(
            f"sample {token}: labels must be class indices 0..{len(CLASS_NAMES) - 1}"
        )


# --- the result -------------------------------------------------------------------------------


def _clean(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


@dataclass(frozen=True)
class NdsResult:
    """The devkit's detection metrics for one evaluation.

    ``tp_errors`` are the class means (mATE, mASE, mAOE, mAVE, mAAE) keyed by the devkit's names
    (``trans_err``, ...); per-class values are NaN where the devkit leaves a metric out (velocity
    and attribute of barriers and cones, orientation of cones).
    """

    nds: float
    mean_ap: float
    tp_errors: dict[str, float]
    tp_scores: dict[str, float]
    class_ap: dict[str, float]  # mean over the distance thresholds
    class_ap_by_threshold: dict[str, dict[float, float]]
    class_tp_errors: dict[str, dict[str, float]]
    num_samples: int
    num_predictions: int  # after the devkit's range filter
    num_ground_truth: int  # after the devkit's range and empty-box filters
    eval_config: str
    eval_set: str | None  # None: exactly the samples given
    devkit_version: str | None
    results_path: str | None  # the results JSON, when kept

    def as_dict(self) -> dict[str, Any]:
        """JSON-safe (NaN becomes null)."""
        return {
            "nds": self.nds,
            "mean_ap": self.mean_ap,
            "tp_errors": {k: _clean(v) for k, v in self.tp_errors.items()},
            "tp_scores": {k: _clean(v) for k, v in self.tp_scores.items()},
            "class_ap": {k: _clean(v) for k, v in self.class_ap.items()},
            "class_ap_by_threshold": {
                c: {str(t): _clean(v) for t, v in d.items()}
                for c, d in self.class_ap_by_threshold.items()
            },
            "class_tp_errors": {
                c: {k: _clean(v) for k, v in d.items()} for c, d in self.class_tp_errors.items()
            },
            "num_samples": self.num_samples,
            "num_predictions": self.num_predictions,
            "num_ground_truth": self.num_ground_truth,
            "eval_config": self.eval_config,
            "eval_set": self.eval_set,
            "devkit_version": self.devkit_version,
            "results_path": self.results_path,
        }


# --- the devkit driver ------------------------------------------------------------------------


def _require_devkit(what: str):
    try:
        import nuscenes  # noqa: F401
        from nuscenes.eval.detection.evaluate import DetectionEval
    except ImportError as exc:
        raise NuScenesDevkitMissing(what) from exc
    return DetectionEval


def load_nuscenes(dataroot: str | Path, version: str, verbose: bool = False):
    """``nuscenes.NuScenes(version, dataroot)`` with a clear error for a missing table folder."""
    _require_devkit("loading nuScenes")
    from nuscenes import NuScenes

    root = Path(dataroot)
    if not (root / version).is_dir():
        raise FileNotFoundError(f"no nuScenes tables for version {version!r} under {root}")
    return NuScenes(version=version, dataroot=str(root), verbose=verbose)


def sample_to_global(nusc, sample_token: str, frame: Literal["ego", "lidar"]) -> RigidTransform:
    """Transform of the sample's model frame (LIDAR_TOP key frame's ego or LiDAR) to global."""
    try:
        sample = nusc.get("sample", sample_token)
    except KeyError:
        raise NdsInputError(f"sample {sample_token!r} is not in the dataset") from None
    if "LIDAR_TOP" not in sample["data"]:
        raise NdsInputError(f"sample {sample_token}: no LIDAR_TOP sample data")
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    ego2global = RigidTransform.from_record(nusc.get("ego_pose", sd["ego_pose_token"]))
    if frame == "ego":
        return ego2global
    if frame == "lidar":
        lidar2ego = RigidTransform.from_record(
            nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        )
        return lidar2ego.then(ego2global)
    raise NdsInputError(f"frame must be 'ego' or 'lidar', got {frame!r}")


def write_results(
    nusc,
    detections: Mapping[str, Detections],
    path: str | Path,
    frame: Literal["ego", "lidar"] = "ego",
    max_boxes: int = 500,
) -> Path:
    """Write the nuScenes detection results JSON (``meta`` + ``results``) for ``detections``."""
    results: dict[str, list[dict[str, Any]]] = {}
    for token, dets in detections.items():
        _check_detections(token, dets, max_boxes)
        results[token] = to_global_boxes(token, dets, sample_to_global(nusc, token, frame))
    path = Path(path)
    path.write_text(json.dumps({"meta": META, "results": results}))
    return path


def _subset_eval_class():
    """A ``DetectionEval`` whose ground truth and predictions are exactly the given samples."""
    detection_eval = _require_devkit("NDS")
    from nuscenes.eval.common.loaders import (
        add_center_dist,
        filter_eval_boxes,
        load_gt_of_sample_tokens,
        load_prediction_of_sample_tokens,
    )
    from nuscenes.eval.detection.data_classes import DetectionBox

    class SampleSubsetEval(detection_eval):
        # The parent's __init__ with the sample list in place of a named split; evaluate() is the
        # devkit's own.
        def __init__(self, nusc, config, result_path, sample_tokens, output_dir, verbose=False):
            self.nusc = nusc
            self.result_path = str(result_path)
            self.eval_set = None
            self.output_dir = str(output_dir)
            self.verbose = verbose
            self.cfg = config
            self.plot_dir = str(Path(output_dir) / "plots")
            tokens = list(sample_tokens)
            self.pred_boxes, self.meta = load_prediction_of_sample_tokens(
                self.result_path, config.max_boxes_per_sample, DetectionBox, tokens, verbose
            )
            self.gt_boxes = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=verbose)
            self.pred_boxes = add_center_dist(nusc, self.pred_boxes)
            self.gt_boxes = add_center_dist(nusc, self.gt_boxes)
            self.pred_boxes = filter_eval_boxes(nusc, self.pred_boxes, config.class_range, verbose)
            self.gt_boxes = filter_eval_boxes(nusc, self.gt_boxes, config.class_range, verbose)
            self.sample_tokens = self.gt_boxes.sample_tokens

    return SampleSubsetEval


def evaluate_nds(
    nusc,
    detections: Mapping[str, Detections],
    *,
    frame: Literal["ego", "lidar"] = "ego",
    eval_set: str | None = None,
    config: str = DEFAULT_CONFIG,
    work_dir: str | Path | None = None,
    verbose: bool = False,
) -> NdsResult:
    """NDS, mAP and the TP errors of ``detections`` (sample token -> boxes) on ``nusc``.

    ``nusc`` is a loaded ``nuscenes.NuScenes`` (see :func:`load_nuscenes`). The results JSON and
    the devkit's output go to ``work_dir`` when given (kept), else to a temporary folder (removed).
    """
    detection_eval = _require_devkit("NDS")
    from nuscenes.eval.common.config import config_factory

    if not detections:
        raise NdsInputError("no samples to evaluate")
    try:
        cfg = config_factory(config)
    except Exception as exc:  # the devkit raises an AssertionError for an unknown name
        raise NdsInputError(f"unknown nuScenes eval config {config!r}: {exc}") from None
    tokens = list(detections)

    if eval_set is not None:
        from nuscenes.eval.common.loaders import get_samples_of_scenes

        try:
            scenes = scenes_of_split(nusc, eval_set)
        except UnknownSplit as exc:
            raise NdsInputError(str(exc)) from None
        split_tokens = set(get_samples_of_scenes(scenes, nusc))
        missing = split_tokens - set(tokens)
        extra = set(tokens) - split_tokens
        if missing or extra:
            raise NdsInputError(
                f"split {eval_set!r} has {len(split_tokens)} samples in this dataset: "
                f"{len(missing)} have no detections, {len(extra)} detections are for samples "
                "outside it (give every sample of the split, Detections.empty() where none)"
            )

    def run(folder: Path, keep: bool) -> NdsResult:
        result_path = write_results(nusc, detections, folder / "results_nusc.json", frame=frame)
        out_dir = folder / "eval"
        if eval_set is None:
            ev = _subset_eval_class()(nusc, cfg, result_path, tokens, out_dir, verbose=verbose)
        else:
            ev = detection_eval(
                nusc, cfg, str(result_path), eval_set, output_dir=str(out_dir), verbose=verbose
            )
        metrics, _ = ev.evaluate()
        if keep:
            summary = metrics.serialize()
            (folder / "metrics_summary.json").write_text(json.dumps(summary, indent=2))
        return NdsResult(
            nds=float(metrics.nd_score),
            mean_ap=float(metrics.mean_ap),
            tp_errors={k: float(v) for k, v in metrics.tp_errors.items()},
            tp_scores={k: float(v) for k, v in metrics.tp_scores.items()},
            class_ap={c: float(v) for c, v in metrics.mean_dist_aps.items()},
            class_ap_by_threshold={
                c: {float(t): float(metrics.get_label_ap(c, t)) for t in cfg.dist_ths}
                for c in cfg.class_names
            },
            class_tp_errors={
                c: {m: float(metrics.get_label_tp(c, m)) for m in TP_METRICS}
                for c in cfg.class_names
            },
            num_samples=len(tokens),
            num_predictions=len(ev.pred_boxes.all),
            num_ground_truth=len(ev.gt_boxes.all),
            eval_config=config,
            eval_set=eval_set,
            devkit_version=devkit_version(),
            results_path=str(result_path) if keep else None,
        )

    if work_dir is not None:
        folder = Path(work_dir)
        folder.mkdir(parents=True, exist_ok=True)
        return run(folder, keep=True)
    with tempfile.TemporaryDirectory(prefix="bevsplit-nds-") as tmp:
        return run(Path(tmp), keep=False)
