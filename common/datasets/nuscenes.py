"""nuScenes key frames as the model's input: six images, lidar2img, ego pose, CAN bus.

A frame source for the profiler (``--data nuscenes --dataroot DIR``) and the vehicle node. It reads
the dataset through nuscenes-devkit (``nuscenes.NuScenes(version, dataroot)``) and prepares each
sample as BEVFormer's test pipeline does for the chosen model configuration
(:class:`common.perception.model.ModelConfig`), returning :class:`common.perception.model.ModelInputs` with a
:class:`common.perception.model.FrameMeta`.

Frames and transforms (the facts the model and NDS rely on):

- Cameras, in BEVFormer's order: CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK,
  CAM_BACK_LEFT, CAM_BACK_RIGHT.
- The model's BEV frame is the LIDAR_TOP sensor frame of the sample's LiDAR key frame (in nuScenes
  x to the right, y forward, z up). ``lidar2img`` maps a point of that frame to the camera's pixel,
  compensating the ego motion between the LiDAR and the camera timestamps as BEVFormer's data
  converter does (``obtain_sensor2top``: camera -> ego at camera time -> global -> ego at LiDAR time
  -> LiDAR)::

      lidar2img = S @ K4 @ inv(cam2ego) @ inv(ego2global_cam) @ ego2global_lidar @ lidar2ego

  with ``K4`` the 4x4 padded intrinsic and ``S = diag(sx, sy, 1, 1)`` the image resize (BEVFormer's
  ``RandomScaleImageMultiViewImage`` scales the same rows).
- ``FrameMeta.lidar2ego`` is the LIDAR_TOP calibration; the model returns boxes in the ego frame of
  the LiDAR key frame (x forward, y left, z up) through it. ``FrameMeta.ego2global_*`` is that key
  frame's ego pose, which is what :mod:`common.datasets.nds` uses to put boxes in the global frame.
- ``can_bus`` (18 values) as BEVFormer's dataset fills it: [0:3] ego translation and [3:7] its
  rotation quaternion (w, x, y, z) from the LiDAR key frame's ego pose, [7:10] acceleration,
  [10:13] rotation rate, [13:16] velocity (ego frame) from the CAN-bus expansion's ``pose``
  messages, [16] the ego yaw ("patch angle") in radians in [0, 2 pi) and [17] in degrees.
  BEVFormer's converter takes [7:16] from the first ``pose`` message after the sample timestamp
  (its loop keeps the position of the last message before it, but reads the other fields from the
  loop variable at the break); the last message when none is later. This source does the same.
  When the expansion is absent (or the scene has no CAN data), ``can_bus_mode`` decides: ``"auto"``
  and ``"ego_pose"`` estimate the velocity (ego frame) and the yaw rate from the neighbouring key
  frames' ego poses and leave the acceleration and the roll/pitch rates at zero; ``"zeros"`` leaves
  [7:16] at zero, which is what BEVFormer itself feeds for scenes without CAN data. Each frame says
  which it used (:attr:`NuScenesFrame.can_bus_source`).
- Images are read with Pillow (RGB), resized with bilinear interpolation (half-pixel centres, no
  antialiasing, as OpenCV's ``INTER_LINEAR`` in mmcv) to the configuration's ``original_size``,
  normalised with its ``img_norm`` (BGR for the caffe-style small/base configs: BEVFormer reads
  images with OpenCV and ``to_rgb`` is False there; RGB for tiny) and zero-padded at the bottom and
  right to ``image_size`` (:func:`common.perception.model.inputs.normalize_images`).
- ``timestamp`` is the sample's timestamp in seconds; ``scene_token`` the sample's scene.

The pure parts (:func:`lidar2img_matrix`, :func:`can_bus_vector`, :func:`can_bus_from_messages`,
:func:`motion_from_poses`, :func:`prepare_images`) take numbers and arrays, not the devkit; only
:class:`NuScenesSource` touches files. nuscenes-devkit is the optional extra ``nuscenes``: this
module imports without it and raises :class:`~common.datasets.nds.NuScenesDevkitMissing` when it is needed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from common.datasets.nds import NuScenesDevkitMissing, load_nuscenes
from common.datasets.splits import UnknownSplit, scenes_of_split
from common.perception.model.configs import ModelConfig, get_config
from common.perception.model.inputs import NUM_CAN_BUS, FrameMeta, ModelInputs, normalize_images

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR = "LIDAR_TOP"
CanBusMode = Literal["auto", "can_bus", "ego_pose", "zeros"]
CAN_BUS_MODES: tuple[str, ...] = ("auto", "can_bus", "ego_pose", "zeros")


class NuScenesSourceError(ValueError):
    """The dataset or a request cannot give a frame (names the sample, camera or option)."""


# --- pure geometry ----------------------------------------------------------------------------


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    a = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if a.shape != (4,) or not math.isfinite(n) or n < 1e-9:
        raise NuScenesSourceError(f"not a rotation quaternion (w, x, y, z): {q!r}")
    w, x, y, z = a / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """4x4 homogeneous transform of a nuScenes pose (translation, (w, x, y, z) rotation)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def quaternion_yaw(q: Sequence[float]) -> float:
    """Yaw (radians, -pi..pi) of the x axis rotated by ``q``, as the devkit's ``quaternion_yaw``."""
    v = quaternion_matrix(q)[:, 0]
    return math.atan2(v[1], v[0])


def lidar2img_matrix(
    intrinsic: np.ndarray,
    cam2ego: np.ndarray,
    ego2global_cam: np.ndarray,
    lidar2ego: np.ndarray,
    ego2global_lidar: np.ndarray,
    scale: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """LiDAR point (homogeneous) -> (u*d, v*d, d, 1) in the resized image; see the module doc."""
    k = np.asarray(intrinsic, dtype=np.float64)
    if k.shape != (3, 3):
        raise NuScenesSourceError(f"camera intrinsic must be 3x3, got shape {k.shape}")
    viewpad = np.eye(4)
    viewpad[:3, :3] = k
    lidar2global = ego2global_lidar @ lidar2ego
    global2cam = np.linalg.inv(ego2global_cam @ cam2ego)
    s = np.diag([float(scale[0]), float(scale[1]), 1.0, 1.0])
    return s @ viewpad @ global2cam @ lidar2global


@dataclass(frozen=True)
class EgoMotion:
    """The CAN-bus motion fields: acceleration, rotation rate, velocity (ego frame)."""

    accel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_rate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


def can_bus_vector(
    ego2global_translation: Sequence[float],
    ego2global_rotation: Sequence[float],
    motion: EgoMotion,
) -> np.ndarray:
    """BEVFormer's 18-value ``can_bus`` (see the module doc for the layout)."""
    out = np.zeros(NUM_CAN_BUS)
    out[0:3] = np.asarray(ego2global_translation, dtype=np.float64)
    out[3:7] = np.asarray(ego2global_rotation, dtype=np.float64)
    out[7:10] = motion.accel
    out[10:13] = motion.rotation_rate
    out[13:16] = motion.velocity
    patch_angle = math.degrees(quaternion_yaw(ego2global_rotation))
    if patch_angle < 0:
        patch_angle += 360.0
    out[16] = math.radians(patch_angle)
    out[17] = patch_angle
    return out


def _triple(msg: Mapping[str, Any], key: str) -> tuple[float, float, float]:
    try:
        v = [float(x) for x in msg[key]]
    except (KeyError, TypeError, ValueError):
        raise NuScenesSourceError(f"CAN-bus pose message lacks a numeric {key!r} triple") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise NuScenesSourceError(f"CAN-bus pose field {key!r} must be 3 finite numbers, got {v}")
    return (v[0], v[1], v[2])


def can_bus_from_messages(messages: Sequence[Mapping[str, Any]], timestamp_us: int) -> EgoMotion:
    """Motion fields for a sample at ``timestamp_us`` from CAN-bus ``pose`` messages (BEVFormer's
    choice: the first message with ``utime`` later than the sample, else the last message)."""
    if not messages:
        raise NuScenesSourceError("no CAN-bus pose messages")
    chosen = messages[-1]
    for i, msg in enumerate(messages):
        try:
            utime = int(msg["utime"])
        except (KeyError, TypeError, ValueError):
            raise NuScenesSourceError(f"CAN-bus pose message {i} has no integer 'utime'") from None
        if utime > timestamp_us:
            chosen = msg
            break
    return EgoMotion(
        accel=_triple(chosen, "accel"),
        rotation_rate=_triple(chosen, "rotation_rate"),
        velocity=_triple(chosen, "vel"),
    )


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def motion_from_poses(
    current: tuple[Sequence[float], Sequence[float]],
    before: tuple[Sequence[float], Sequence[float], float] | None,
    after: tuple[Sequence[float], Sequence[float], float] | None,
) -> EgoMotion:
    """Velocity (ego frame) and yaw rate from neighbouring ego poses; acceleration left at zero.

    ``current`` is (translation, rotation); ``before``/``after`` are (translation, rotation, dt)
    with dt the time from/to the current pose in seconds (positive). A central difference when both
    are given, a one-sided one otherwise, zeros when neither is.
    """
    if before is None and after is None:
        return EgoMotion()
    t0, q0, dt0 = before if before is not None else (current[0], current[1], 0.0)
    t1, q1, dt1 = after if after is not None else (current[0], current[1], 0.0)
    dt = float(dt0) + float(dt1)
    if not dt > 0:
        raise NuScenesSourceError(f"ego poses must be at increasing times, got dt={dt}")
    rot = quaternion_matrix(current[1])
    v_global = (np.asarray(t1, np.float64) - np.asarray(t0, np.float64)) / dt
    v_ego = rot.T @ v_global
    yaw_rate = _wrap(quaternion_yaw(q1) - quaternion_yaw(q0)) / dt
    return EgoMotion(
        velocity=(float(v_ego[0]), float(v_ego[1]), float(v_ego[2])),
        rotation_rate=(0.0, 0.0, yaw_rate),
    )


def resize_bilinear(rgb: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) -> (h, w, 3) float32, bilinear with half-pixel centres and no antialiasing; an
    image already of that size is returned as it is."""
    if np.shape(rgb)[:2] == tuple(size_hw):
        return np.asarray(rgb)  # unchanged (uint8 stays uint8: normalisation converts once)
    a = np.asarray(rgb, dtype=np.float32)
    t = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]
    out = F.interpolate(t, size=tuple(size_hw), mode="bilinear", align_corners=False)
    return out[0].permute(1, 2, 0).numpy()


def prepare_images(
    images: Sequence[np.ndarray], config: ModelConfig
) -> tuple[Any, list[tuple[float, float]]]:
    """RGB uint8 (H, W, 3) per camera -> float32 tensor (N, 3, *image_size) and each (sx, sy)."""
    if len(images) != config.num_cams:
        raise NuScenesSourceError(f"expected {config.num_cams} camera images, got {len(images)}")
    oh, ow = config.original_size
    resized, scales = [], []
    for i, img in enumerate(images):
        a = np.asarray(img)
        if a.ndim != 3 or a.shape[2] != 3:
            raise NuScenesSourceError(f"camera {i}: expected an (H, W, 3) image, got {a.shape}")
        h, w = a.shape[:2]
        resized.append(resize_bilinear(a, (oh, ow)))
        scales.append((ow / w, oh / h))
    batch = normalize_images(np.stack(resized), config.img_norm, tuple(config.image_size))
    return torch.from_numpy(batch), scales


# --- the devkit driver ------------------------------------------------------------------------


def detect_version(dataroot: str | Path) -> str:
    """The one nuScenes table folder (``v1.0-*`` with a ``sample.json``) under ``dataroot``."""
    root = Path(dataroot)
    if not root.is_dir():
        raise NuScenesSourceError(f"nuScenes dataroot {root} is not a directory")
    found = sorted(p.name for p in root.glob("v1.0-*") if (p / "sample.json").is_file())
    if not found:
        raise NuScenesSourceError(f"no nuScenes tables (v1.0-*/sample.json) under {root}")
    if len(found) > 1:
        raise NuScenesSourceError(
            f"several nuScenes versions under {root} ({', '.join(found)}); name one"
        )
    return found[0]


@dataclass(frozen=True)
class NuScenesFrame:
    """One key frame, ready for the model, and where it came from."""

    inputs: ModelInputs  # images (6, 3, H, W) float32 and one FrameMeta
    sample_token: str
    scene_name: str
    index_in_scene: int
    timestamp_us: int
    can_bus_source: str  # "can_bus", "ego_pose" or "zeros"
    image_paths: tuple[str, ...]

    @property
    def meta(self) -> FrameMeta:
        return self.inputs.meta


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image  # Pillow: 6 ms at the vehicle's start, which reads no image then

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


class NuScenesSource:
    """Key frames of a nuScenes dataroot in scene order (scenes by name, samples by ``next``).

    ``version`` is the table folder (``v1.0-trainval``, ``v1.0-mini``, ...), found by
    :func:`detect_version` when not given. ``scenes`` (names) or ``split`` (a devkit split such as
    ``"val"`` or ``"mini_val"``, or a custom split of ``<dataroot>/<version>/splits.json``, see
    :mod:`common.datasets.splits`) select the scenes; ``max_frames`` stops early. ``nusc`` reuses an already loaded ``NuScenes``.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        config: ModelConfig | str = "base",
        *,
        scenes: Sequence[str] | None = None,
        split: str | None = None,
        max_frames: int | None = None,
        can_bus_mode: CanBusMode = "auto",
        nusc: Any = None,
        verbose: bool = False,
    ) -> None:
        self.config = get_config(config) if isinstance(config, str) else config
        if can_bus_mode not in CAN_BUS_MODES:
            raise NuScenesSourceError(
                f"can_bus_mode must be one of {', '.join(CAN_BUS_MODES)}, got {can_bus_mode!r}"
            )
        if self.config.num_cams != len(CAMERAS):
            raise NuScenesSourceError(
                f"model {self.config.name!r} takes {self.config.num_cams} cameras; nuScenes has 6"
            )
        if max_frames is not None and max_frames < 1:
            raise NuScenesSourceError(f"max_frames must be at least 1, got {max_frames}")
        self.dataroot = Path(dataroot)
        self.can_bus_mode = can_bus_mode
        if nusc is None:
            version = version or detect_version(self.dataroot)
            nusc = load_nuscenes(self.dataroot, version, verbose=verbose)
        self.nusc = nusc
        self._can = self._open_can_bus() if can_bus_mode in ("auto", "can_bus") else None
        self._can_cache: dict[str, list[dict[str, Any]] | None] = {}
        self._tokens = self._select(scenes, split, max_frames)

    # selection ---------------------------------------------------------------------------------
    def _select(self, scenes, split, max_frames) -> list[tuple[str, str, int]]:
        by_name = {s["name"]: s for s in self.nusc.scene}
        if scenes is not None and split is not None:
            raise NuScenesSourceError("give scenes or split, not both")
        if split is not None:
            try:
                names = [n for n in scenes_of_split(self.nusc, split) if n in by_name]
            except UnknownSplit as exc:
                raise NuScenesSourceError(str(exc)) from None
            if not names:
                raise NuScenesSourceError(f"no scene of split {split!r} is in this dataroot")
        elif scenes is not None:
            unknown = [n for n in scenes if n not in by_name]
            if unknown:
                raise NuScenesSourceError(f"scene {unknown[0]!r} is not in this dataroot")
            names = list(scenes)
        else:
            names = list(by_name)
        out: list[tuple[str, str, int]] = []
        for name in sorted(names):
            token = by_name[name]["first_sample_token"]
            index = 0
            while token:
                out.append((token, name, index))
                if max_frames is not None and len(out) >= max_frames:
                    return out
                token = self.nusc.get("sample", token)["next"]
                index += 1
        return out

    def __len__(self) -> int:
        return len(self._tokens)

    @property
    def sample_tokens(self) -> list[str]:
        return [t for t, _, _ in self._tokens]

    @property
    def selection(self) -> list[tuple[str, str, int]]:
        """(sample token, scene name, index in the scene) of each selected frame, in order."""
        return list(self._tokens)

    def frame_at(self, i: int) -> NuScenesFrame:
        """The ``i``-th frame of the selection."""
        return self._frame(*self._tokens[i])

    def __iter__(self) -> Iterator[NuScenesFrame]:
        for token, name, index in self._tokens:
            yield self._frame(token, name, index)

    def frame(self, sample_token: str) -> NuScenesFrame:
        """The frame of one sample (of the selection)."""
        for token, name, index in self._tokens:
            if token == sample_token:
                return self._frame(token, name, index)
        raise NuScenesSourceError(f"sample {sample_token!r} is not in this source's selection")

    # CAN bus -----------------------------------------------------------------------------------
    def _open_can_bus(self):
        if not (self.dataroot / "can_bus").is_dir():
            if self.can_bus_mode == "can_bus":
                raise NuScenesSourceError(
                    f"can_bus_mode 'can_bus' but the CAN-bus expansion is not in "
                    f"{self.dataroot / 'can_bus'}"
                )
            return None
        try:
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus
        except ImportError as exc:
            raise NuScenesDevkitMissing("reading the CAN bus") from exc
        return NuScenesCanBus(dataroot=str(self.dataroot))

    def _pose_messages(self, scene_name: str) -> list[dict[str, Any]] | None:
        if self._can is None:
            return None
        if scene_name not in self._can_cache:
            try:
                msgs = self._can.get_messages(scene_name, "pose", print_warnings=False)
            except Exception:  # the devkit raises Exception for scenes without CAN data
                msgs = None
            if msgs is None and self.can_bus_mode == "can_bus":
                raise NuScenesSourceError(f"scene {scene_name} has no CAN-bus pose messages")
            self._can_cache[scene_name] = msgs or None
        return self._can_cache[scene_name]

    def _lidar_pose(self, sample_token: str) -> tuple[list[float], list[float], int]:
        sample = self.nusc.get("sample", sample_token)
        sd = self.nusc.get("sample_data", sample["data"][LIDAR])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return pose["translation"], pose["rotation"], int(sd["timestamp"])

    def _pose_motion(self, sample: Mapping[str, Any]) -> EgoMotion:
        t, q, ts = self._lidar_pose(sample["token"])
        before = after = None
        if sample["prev"]:
            pt, pq, pts = self._lidar_pose(sample["prev"])
            before = (pt, pq, (ts - pts) * 1e-6)
        if sample["next"]:
            nt, nq, nts = self._lidar_pose(sample["next"])
            after = (nt, nq, (nts - ts) * 1e-6)
        return motion_from_poses((t, q), before, after)

    # frames ------------------------------------------------------------------------------------
    def _frame(self, token: str, scene_name: str, index: int) -> NuScenesFrame:
        nusc = self.nusc
        sample = nusc.get("sample", token)
        data = sample["data"]
        if LIDAR not in data:
            raise NuScenesSourceError(f"sample {token}: no {LIDAR} key frame")
        lidar_sd = nusc.get("sample_data", data[LIDAR])
        lidar_cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        lidar_pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
        lidar2ego = pose_matrix(lidar_cs["translation"], lidar_cs["rotation"])
        ego2global_lidar = pose_matrix(lidar_pose["translation"], lidar_pose["rotation"])

        rgb, paths, cams = [], [], []
        for cam in CAMERAS:
            if cam not in data:
                raise NuScenesSourceError(f"sample {token}: no {cam} key frame")
            sd = nusc.get("sample_data", data[cam])
            path = self.dataroot / sd["filename"]
            if not path.is_file():
                raise NuScenesSourceError(f"sample {token}: {cam} image missing: {path}")
            rgb.append(_read_rgb(path))
            paths.append(str(path))
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            if not cs.get("camera_intrinsic"):
                raise NuScenesSourceError(f"sample {token}: {cam} has no camera intrinsic")
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            cams.append((cs, pose))
        images, scales = prepare_images(rgb, self.config)
        lidar2img = np.stack(
            [
                lidar2img_matrix(
                    np.asarray(cs["camera_intrinsic"], dtype=np.float64),
                    pose_matrix(cs["translation"], cs["rotation"]),
                    pose_matrix(pose["translation"], pose["rotation"]),
                    lidar2ego,
                    ego2global_lidar,
                    scale,
                )
                for (cs, pose), scale in zip(cams, scales, strict=True)
            ]
        )

        source = "zeros"
        motion = EgoMotion()
        messages = self._pose_messages(scene_name) if self.can_bus_mode != "zeros" else None
        if messages is not None:
            motion, source = can_bus_from_messages(messages, int(sample["timestamp"])), "can_bus"
        elif self.can_bus_mode in ("auto", "ego_pose"):
            motion, source = self._pose_motion(sample), "ego_pose"
        can_bus = can_bus_vector(lidar_pose["translation"], lidar_pose["rotation"], motion)

        meta = FrameMeta(
            lidar2img=lidar2img,
            img_shape=tuple(self.config.image_size),
            ori_shape=tuple(self.config.original_size),
            ego2global_translation=np.asarray(lidar_pose["translation"], dtype=np.float64),
            ego2global_rotation=np.asarray(lidar_pose["rotation"], dtype=np.float64),
            can_bus=can_bus,
            scene_token=sample["scene_token"],
            timestamp=int(sample["timestamp"]) * 1e-6,
            lidar2ego=lidar2ego,
        )
        return NuScenesFrame(
            inputs=ModelInputs(images=images, meta=meta),
            sample_token=token,
            scene_name=scene_name,
            index_in_scene=index,
            timestamp_us=int(sample["timestamp"]),
            can_bus_source=source,
            image_paths=tuple(paths),
        )
