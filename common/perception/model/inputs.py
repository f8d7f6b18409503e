"""What the model consumes: camera images plus the per-frame metadata the cloud part needs.

``images`` are the network input exactly as BEVFormer's test pipeline produces it: normalised
(see :func:`normalize_images`) and padded to the configuration's ``image_size``, float32, shape
(6, 3, H, W) for one frame or (B, 6, 3, H, W) for a batch.

:class:`FrameMeta` carries, per frame:

- ``lidar2img`` (6, 4, 4): LiDAR-frame point -> image pixel (homogeneous) for each camera, in the
  padded image's pixel coordinates (BEVFormer builds it as ``viewpad @ lidar2cam``);
- ``img_shape`` (H, W): the padded image size the features cover (BEVFormer normalises projected
  points by it); ``ori_shape`` (H, W): the image before padding;
- ``ego2global_translation`` (3,) metres and ``ego2global_rotation`` (4,) quaternion (w, x, y, z);
- ``lidar2ego`` (4, 4): the LiDAR frame the BEV grid lives in, relative to the ego frame; boxes are
  returned in the ego frame through it;
- ``can_bus`` (18,): as BEVFormer's dataset fills it: [0:3] ego translation in the global frame,
  [3:7] the rotation quaternion, [7:16] the CAN-bus accelerations/rates/speeds, [16] the ego yaw in
  radians (0..2pi) and [17] the same in degrees. The cloud turns [0:3] and [17] into deltas against
  the previous frame (see :class:`~common.perception.model.history.BEVHistory`);
- ``scene_token`` (str) and ``timestamp`` (float seconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.perception.model.errors import FrameMetaError, ModelInputError

NUM_CAN_BUS = 18
MAX_TOKEN_LEN = 256
_MAX_ABS = 1e9  # bound on any metadata number: large enough for global coordinates, not more


def _array(d: dict[str, Any], name: str, shape: tuple[int, ...]) -> np.ndarray:
    if name not in d:
        raise FrameMetaError(name, "missing")
    value = d[name]
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameMetaError(name, f"expected numbers of shape {shape}") from None
    if isinstance(value, (str, bytes)) or a.shape != shape:
        raise FrameMetaError(name, f"expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FrameMetaError(name, "contains a non-finite value")
    if np.any(np.abs(a) > _MAX_ABS):
        raise FrameMetaError(name, f"contains a value beyond +-{_MAX_ABS:g}")
    return a


def _shape2(d: dict[str, Any], name: str) -> tuple[int, int]:
    if name not in d:
        raise FrameMetaError(name, "missing")
    v = d[name]
    if (
        not isinstance(v, (list, tuple))
        or len(v) != 2
        or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in v)
    ):
        raise FrameMetaError(name, f"expected two integers (H, W), got {v!r}")
    if not all(1 <= x <= 16384 for x in v):
        raise FrameMetaError(name, f"sizes must be in 1..16384, got {v!r}")
    return (int(v[0]), int(v[1]))


@dataclass(frozen=True, eq=False)
class FrameMeta:
    """Per-frame calibration, pose and identity (validated on construction)."""

    lidar2img: np.ndarray
    img_shape: tuple[int, int]
    ori_shape: tuple[int, int]
    ego2global_translation: np.ndarray
    ego2global_rotation: np.ndarray
    can_bus: np.ndarray
    scene_token: str
    timestamp: float
    lidar2ego: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        # Re-validate through the wire form so both construction paths check the same things.
        checked = _validate(self._as_dict(), num_cams=None)
        for key, value in checked.items():
            object.__setattr__(self, key, value)

    @property
    def num_cams(self) -> int:
        return int(self.lidar2img.shape[0])

    def _as_dict(self) -> dict[str, Any]:
        return {
            "lidar2img": self.lidar2img,
            "img_shape": self.img_shape,
            "ori_shape": self.ori_shape,
            "ego2global_translation": self.ego2global_translation,
            "ego2global_rotation": self.ego2global_rotation,
            "can_bus": self.can_bus,
            "scene_token": self.scene_token,
            "timestamp": self.timestamp,
            "lidar2ego": self.lidar2ego,
        }

    def to_wire(self) -> dict[str, Any]:
        """Plain msgpack-friendly values: str, int, float and (nested) lists of floats."""
        return {
            "lidar2img": self.lidar2img.tolist(),
            "img_shape": list(self.img_shape),
            "ori_shape": list(self.ori_shape),
            "ego2global_translation": self.ego2global_translation.tolist(),
            "ego2global_rotation": self.ego2global_rotation.tolist(),
            "can_bus": self.can_bus.tolist(),
            "scene_token": self.scene_token,
            "timestamp": float(self.timestamp),
            "lidar2ego": self.lidar2ego.tolist(),
        }

    @classmethod
    def from_wire(cls, d: Any) -> FrameMeta:
        """Inverse of :meth:`to_wire`; raises :class:`FrameMetaError` naming the bad field."""
        if not isinstance(d, dict):
            raise FrameMetaError("<root>", f"expected a mapping, got {type(d).__name__}")
        unknown = sorted(set(map(str, d)) - set(_FIELDS))
        if unknown:
            raise FrameMetaError(unknown[0], "unknown field")
        return cls(**_validate(d, num_cams=None))


_FIELDS = (
    "lidar2img",
    "img_shape",
    "ori_shape",
    "ego2global_translation",
    "ego2global_rotation",
    "can_bus",
    "scene_token",
    "timestamp",
    "lidar2ego",
)


def _validate(d: dict[str, Any], num_cams: int | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "lidar2img" not in d:
        raise FrameMetaError("lidar2img", "missing")
    try:
        n = len(d["lidar2img"])
    except TypeError:
        n = 0
    if num_cams is not None and n != num_cams:
        raise FrameMetaError("lidar2img", f"expected {num_cams} cameras, got {n}")
    if not 1 <= n <= 16:
        raise FrameMetaError("lidar2img", f"expected (N, 4, 4) with 1..16 cameras, got {n}")
    out["lidar2img"] = _array(d, "lidar2img", (n, 4, 4))
    out["img_shape"] = _shape2(d, "img_shape")
    out["ori_shape"] = _shape2(d, "ori_shape")
    out["ego2global_translation"] = _array(d, "ego2global_translation", (3,))
    q = _array(d, "ego2global_rotation", (4,))
    if not 0.9 < float(np.linalg.norm(q)) < 1.1:
        raise FrameMetaError("ego2global_rotation", "is not a unit quaternion (w, x, y, z)")
    out["ego2global_rotation"] = q
    out["can_bus"] = _array(d, "can_bus", (NUM_CAN_BUS,))
    token = d.get("scene_token")
    if not isinstance(token, str) or len(token) > MAX_TOKEN_LEN:
        raise FrameMetaError("scene_token", f"expected a string of at most {MAX_TOKEN_LEN} chars")
    out["scene_token"] = token
    ts = d.get("timestamp")
    if (
        isinstance(ts, bool)
        or not isinstance(ts, (int, float, np.integer, np.floating))
        or not math.isfinite(ts)
    ):
        raise FrameMetaError("timestamp", f"expected a finite number of seconds, got {ts!r}")
    out["timestamp"] = float(ts)
    out["lidar2ego"] = _array(d, "lidar2ego", (4, 4)) if "lidar2ego" in d else np.eye(4)
    return out


@dataclass(frozen=True, eq=False)
class ModelInputs:
    """Images (6,3,H,W) with one FrameMeta, or (B,6,3,H,W) with a list of B FrameMeta."""

    images: Any  # torch.Tensor (kept Any so this module does not import torch)
    meta: FrameMeta | list[FrameMeta]

    @property
    def batched(self) -> bool:
        return self.images.dim() == 5

    def metas(self) -> list[FrameMeta]:
        return list(self.meta) if isinstance(self.meta, (list, tuple)) else [self.meta]


def check_meta(metas: Any, batched: bool, batch: int, num_cams: int, image_size: tuple[int, int]):
    """The metadata matching a (batched or not) input; returns the list of FrameMeta."""
    if batched:
        if not isinstance(metas, (list, tuple)) or len(metas) != batch:
            raise ModelInputError(f"batched input needs a list of {batch} FrameMeta, got {metas!r}")
        items = list(metas)
    else:
        if isinstance(metas, (list, tuple)):
            raise ModelInputError("unbatched input takes one FrameMeta, not a list")
        items = [metas]
    for i, m in enumerate(items):
        if not isinstance(m, FrameMeta):
            raise ModelInputError(f"meta[{i}] is a {type(m).__name__}, expected FrameMeta")
        if m.num_cams != num_cams:
            raise ModelInputError(
                f"meta[{i}].lidar2img has {m.num_cams} cameras, expected {num_cams}"
            )
        if tuple(m.img_shape) != tuple(image_size):
            raise ModelInputError(
                f"meta[{i}].img_shape is {m.img_shape}, the model expects {tuple(image_size)}"
            )
    return items


def normalize_images(rgb: np.ndarray, norm: tuple, pad_to: tuple[int, int]) -> np.ndarray:
    """BEVFormer's ``NormalizeMultiviewImage`` + ``PadMultiViewImage`` on (N, H, W, 3) RGB 0..255.

    ``norm`` is a config's ``img_norm`` (mean, std, to_rgb); returns float32 (N, 3, Hp, Wp).
    """
    a = np.asarray(rgb, dtype=np.float32)
    if a.ndim != 4 or a.shape[-1] != 3:
        raise ModelInputError(f"images must be (N, H, W, 3) RGB, got shape {a.shape}")
    mean, std, to_rgb = norm
    if not to_rgb:
        a = a[..., ::-1]  # the caffe-style configs take BGR
    a = (a - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    n, h, w, _ = a.shape
    ph, pw = pad_to
    if h > ph or w > pw:
        raise ModelInputError(f"image {h}x{w} larger than the padded size {ph}x{pw}")
    out = np.zeros((n, ph, pw, 3), np.float32)
    out[:, :h, :w] = a
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def _yaw_rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_meta(
    rng: np.random.Generator,
    image_size: tuple[int, int],
    original_size: tuple[int, int],
    num_cams: int = 6,
    scene_token: str = "synthetic-scene",
    timestamp: float = 0.0,
) -> FrameMeta:
    """A plausible nuScenes-like rig: six cameras around the ego, LiDAR rotated -90 deg in yaw."""
    h, w = original_size
    fov = math.radians(70.0)
    f = (w / 2) / math.tan(fov / 2)
    intr = np.eye(4)
    intr[0, 0] = intr[1, 1] = f
    intr[0, 2], intr[1, 2] = w / 2, h / 2
    # LiDAR frame as nuScenes' LIDAR_TOP: x to the right, y forward (yaw -90 deg from ego), 1.84 m up
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = _yaw_rot(-math.pi / 2)
    lidar2ego[:3, 3] = [0.94, 0.0, 1.84]
    mats = []
    for i in range(num_cams):
        yaw_ego = 2 * math.pi * i / num_cams + rng.uniform(-0.02, 0.02)
        yaw = yaw_ego + math.pi / 2  # the same direction in the LiDAR frame
        d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        x_c = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        y_c = np.array([0.0, 0.0, -1.0])
        r_cam2lidar = np.stack([x_c, y_c, d], axis=1)
        t_cam = d * 0.5 + np.array([0.0, 0.0, -0.3])
        lidar2cam = np.eye(4)
        lidar2cam[:3, :3] = r_cam2lidar.T
        lidar2cam[:3, 3] = -r_cam2lidar.T @ t_cam
        mats.append(intr @ lidar2cam)
    yaw_g = float(rng.uniform(0, 2 * math.pi))
    quat = np.array([math.cos(yaw_g / 2), 0.0, 0.0, math.sin(yaw_g / 2)])
    trans = np.array([rng.uniform(300, 1500), rng.uniform(300, 1500), 0.0])
    can_bus = np.zeros(NUM_CAN_BUS)
    can_bus[0:3] = trans
    can_bus[3:7] = quat
    can_bus[7:16] = rng.normal(0, 0.5, 9)
    can_bus[16] = yaw_g
    can_bus[17] = math.degrees(yaw_g)
    return FrameMeta(
        lidar2img=np.stack(mats),
        img_shape=tuple(image_size),
        ori_shape=tuple(original_size),
        ego2global_translation=trans,
        ego2global_rotation=quat,
        can_bus=can_bus,
        scene_token=scene_token,
        timestamp=timestamp,
        lidar2ego=lidar2ego,
    )
