"""Pictures of what the cameras saw: the six images with 3D boxes projected (ground truth in one
colour, detections in another) and a bird's-eye view of the ego, the boxes and the perception
range. Used by ``bevsplit world show`` and ``bevsplit report --frames``.

Boxes are in the ego frame of the frame's LIDAR_TOP key frame (x forward, y left), as the model and
:func:`common.datasets.ground_truth.ground_truth` give them; ``lidar2img`` (the frame's
``FrameMeta.lidar2img``) and ``lidar2ego`` project them into the images at the model's
``original_size``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from PIL import Image

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt

from common.datasets.accuracy import line_frame
from common.datasets.ground_truth import ground_truth
from common.datasets.nuscenes import CAMERAS, NuScenesSource, NuScenesSourceError
from common.inputs import InputFileError, load_json, parse_json, read_text
from common.perception.cpm.sensors import NUSCENES_CAMERAS
from common.perception.detections import BOX_CORNER_SIGNS, BOX_EDGES, CLASS_NAMES, Detections
from common.perception.model.configs import get_config

GT_COLOUR = "#2ecc40"
DET_COLOUR = "#ff4136"
# the cameras' places in the picture: front row left to right, back row left to right
LAYOUT = (("CAM_FRONT_LEFT", 0, 0), ("CAM_FRONT", 0, 1), ("CAM_FRONT_RIGHT", 0, 2),
          ("CAM_BACK_LEFT", 1, 0), ("CAM_BACK", 1, 1), ("CAM_BACK_RIGHT", 1, 2))  # fmt: skip
CAMERA_ORDER = CAMERAS  # the order of a frame's images (BEVFormer's)


def corners(d: Detections) -> np.ndarray:
    """(N, 8, 3) box corners in the boxes' frame: bottom four then top four."""
    if len(d) == 0:
        return np.zeros((0, 8, 3))
    w, ln, h = d.sizes[:, 0], d.sizes[:, 1], d.sizes[:, 2]
    sx, sy, sz = BOX_CORNER_SIGNS
    x = sx[None] * ln[:, None] / 2
    y = sy[None] * w[:, None] / 2
    z = sz[None] * h[:, None] / 2
    c, s = np.cos(d.yaw)[:, None], np.sin(d.yaw)[:, None]
    return np.stack([c * x - s * y, s * x + c * y, z], -1) + d.centers[:, None]


def _project(pts_ego: np.ndarray, lidar2img: np.ndarray, lidar2ego: np.ndarray):
    e2l = np.linalg.inv(lidar2ego)
    p = np.c_[pts_ego, np.ones(len(pts_ego))] @ (lidar2img @ e2l).T
    return p[:, :2] / np.maximum(p[:, 2:3], 1e-6), p[:, 2]


def _draw_boxes(ax, d: Detections, l2i, l2e, colour, size_hw, lw=1.2) -> int:
    h, w = size_hw
    drawn = 0
    for box in corners(d):
        uv, depth = _project(box, l2i, l2e)
        if (depth < 0.5).any() or not ((uv[:, 0] > -w) & (uv[:, 0] < 2 * w)).all():
            continue
        if uv[:, 0].max() < 0 or uv[:, 0].min() > w or uv[:, 1].max() < 0 or uv[:, 1].min() > h:
            continue
        for a, b in BOX_EDGES:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=lw)
        drawn += 1
    return drawn


def draw_frame(
    images, lidar2img, lidar2ego, gt: Detections | None, dets: Detections | None, title: str,
    out: Path, perception_range: float | None = None,
) -> dict[str, int]:  # fmt: skip
    """Write the picture; returns how many ground-truth and detected boxes were drawn in images."""
    h, w = np.asarray(images[0]).shape[:2]
    fig = plt.figure(figsize=(16, 5.6), dpi=100)
    grid = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 0.62], wspace=0.03, hspace=0.08)
    counts = {"gt": 0, "detections": 0}
    for name, row, col in LAYOUT:
        i = CAMERA_ORDER.index(name)
        ax = fig.add_subplot(grid[row, col])
        ax.imshow(images[i])
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_axis_off()
        ax.text(4, 14, name, color="white", fontsize=8, bbox={"fc": "black", "alpha": 0.5, "lw": 0})
        if gt is not None:
            counts["gt"] += _draw_boxes(ax, gt, lidar2img[i], lidar2ego, GT_COLOUR, (h, w))
        if dets is not None:
            counts["detections"] += _draw_boxes(
                ax, dets, lidar2img[i], lidar2ego, DET_COLOUR, (h, w), 1.0
            )
    bev = fig.add_subplot(grid[:, 3])
    _bev(bev, gt, dets, perception_range)
    fig.suptitle(title, fontsize=10, y=0.99)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return counts


def _bev(ax, gt, dets, rng) -> None:
    r = rng or 50.0
    for d, colour, label in ((gt, GT_COLOUR, "ground truth"), (dets, DET_COLOUR, "detections")):
        if d is None:
            continue
        for k, box in enumerate(corners(d)):
            fp = box[[0, 1, 2, 3, 0], :2]
            # plot with x forward pointing up: (left, forward) = (-y, x)
            ax.plot(-fp[:, 1], fp[:, 0], color=colour, lw=1.0, label=label if k == 0 else None)
    ego = np.array([[3.6, 0.95], [-1.0, 0.95], [-1.0, -0.95], [3.6, -0.95], [3.6, 0.95]])
    ax.fill(-ego[:, 1], ego[:, 0], color="#0074d9", label="ego")
    if rng:
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(
            rng * np.cos(t), rng * np.sin(t), "--", color="grey", lw=0.8, label=f"range {rng:.0f} m"
        )
    ax.set_xlim(-r * 1.05, r * 1.05)
    ax.set_ylim(-r * 1.05, r * 1.05)
    ax.set_aspect("equal")
    ax.set_xlabel("right (m)", fontsize=8)
    ax.set_ylabel("forward (m)", fontsize=8)
    ax.yaxis.set_label_position("right")
    ax.yaxis.tick_right()
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("bird's eye view", fontsize=9)


def frame_images(paths, size_hw) -> list[np.ndarray]:
    """The camera JPEGs resized to the model's ``original_size`` (what lidar2img maps to)."""
    out = []
    for p in paths:
        with Image.open(p) as im:
            out.append(
                np.asarray(im.convert("RGB").resize((size_hw[1], size_hw[0]), Image.BILINEAR))
            )
    return out


def draw_dataroot_sample(dataroot: Path, index: int, out: Path) -> dict[str, int]:
    """``bevsplit world show``: sample ``index`` (scene order) of a dataroot with its ground truth."""
    src = NuScenesSource(dataroot, config="nano")
    if not 0 <= index < len(src):
        raise NuScenesSourceError(
            f"--sample {index} is out of range: the dataroot has {len(src)} samples (0..{len(src) - 1})"
        )
    frame = src.frame(src.sample_tokens[index])
    cfg = get_config("nano")
    gt = ground_truth(src.nusc, frame.sample_token)
    images = frame_images(frame.image_paths, cfg.original_size)
    names = ", ".join(
        f"{CLASS_NAMES[int(k)]} {int((gt.labels == k).sum())}" for k in np.unique(gt.labels)
    )
    title = (f"{frame.scene_name} sample {frame.index_in_scene} ({Path(dataroot).name}): "
             f"{len(gt)} ground-truth boxes ({names})")  # fmt: skip
    return draw_frame(
        images, frame.meta.lidar2img, frame.meta.lidar2ego, gt, None, title, out, 50.0
    )


def run_frames(run_dir: Path) -> list[dict]:
    """The frames of a run that have ground truth (``accuracy.jsonl``), in order."""
    path = Path(run_dir) / "accuracy.jsonl"
    if not path.exists():
        return []
    out = []
    try:
        for i, line in enumerate(read_text(path).splitlines(), start=1):
            if line.strip():
                rec = parse_json(line, f"{path} line {i}")
                if not isinstance(rec, dict) or not {"seq", "sample_token", "detections"} <= set(
                    rec
                ):
                    raise InputFileError(f"{path} line {i}: not a frame record")
                out.append(rec)
    except InputFileError as exc:
        raise NuScenesSourceError(str(exc)) from None
    return out


#: The least score of a CPM object a run's picture draws: the CPM carries the model's top boxes
#: (100 for micro), most of them of low score (the live NDS scores them all, as DetectionEval
#: does); drawn, they would hide the scene. On the main job's frames 0.25 draws about as many
#: boxes as the sample has in ground truth (23 a frame on average).
DRAW_MIN_SCORE = 0.25


def draw_run_frames(run_dir: Path, indices: list[int] | None = None) -> list[Path]:
    """``frames-<i>.png`` for frames ``indices`` of a run (default: the last delivered one): the six
    cameras with the CPM's objects of score at least :data:`DRAW_MIN_SCORE` (red; the title gives
    how many of all) and the ground truth (green) projected, and the bird's-eye view with the
    CPM's perception range. Needs the run's dataroot (its ``summary.json``'s
    ``settings.dataroot``) for the images and calibration."""
    run_dir = Path(run_dir)
    lines = run_frames(run_dir)
    if not lines:
        raise NuScenesSourceError(
            f"{run_dir} has no accuracy.jsonl: its frames had no ground truth (run with --source "
            "world or nuscenes)"
        )
    try:
        summary = load_json(run_dir / "summary.json", allow_nan=True)
    except InputFileError as exc:
        raise NuScenesSourceError(str(exc)) from None
    if not isinstance(summary, dict):
        raise NuScenesSourceError(f"{run_dir}/summary.json is not a run summary")
    settings = summary.get("settings") or {}
    root = (summary.get("camera_frames") or {}).get("dataroot") or settings.get("dataroot")
    if not root or not Path(root).is_dir():
        raise NuScenesSourceError(f"{run_dir}: the run's dataroot {root!r} is not there any more")
    if indices is None:
        delivered = [i for i, x in enumerate(lines) if x.get("delivered")]
        indices = [delivered[-1] if delivered else len(lines) - 1]
    bad = [i for i in indices if not 0 <= i < len(lines)]
    if bad:
        raise NuScenesSourceError(
            f"--frames {bad[0]} is out of range: the run has {len(lines)} frames with ground truth "
            f"(0..{len(lines) - 1})"
        )
    cfg = get_config(settings.get("model") or "nano")
    src = NuScenesSource(root, config=cfg)
    rng = max(s.range_m for s in NUSCENES_CAMERAS)
    written = []
    for i in indices:
        x = lines[i]
        try:
            fb = line_frame(x)
        except (KeyError, TypeError, ValueError) as exc:
            raise NuScenesSourceError(
                f"{run_dir}/accuracy.jsonl frame {i}: bad record ({exc})"
            ) from None
        frame = src.frame(fb.sample_token)
        images = frame_images(frame.image_paths, cfg.original_size)
        state = "in time" if x.get("in_time") else ("late" if x.get("delivered") else "lost")
        shown = fb.detections.where(fb.detections.scores >= DRAW_MIN_SCORE)
        title = (f"{run_dir.name}: frame {i} (seq {x['seq']}), {x['config']}, {state}: "
                 f"{len(fb.detections)} CPM objects, the {len(shown)} of score >= {DRAW_MIN_SCORE:g} "
                 f"drawn (red), {len(fb.ground_truth)} ground truth (green)")  # fmt: skip
        out = run_dir / f"frames-{i}.png"
        draw_frame(images, frame.meta.lidar2img, frame.meta.lidar2ego, fb.ground_truth,
                   shown, title, out, rng)  # fmt: skip
        written.append(out)
    return written
