"""A tiny nuScenes-format dataroot, generated for the tests of the nuScenes source and of NDS.

One scene (named ``scene-0103`` so that it belongs to the devkit's ``mini_val`` split) of a few key
frames 0.5 s apart, with everything ``nuscenes.NuScenes`` loads: the 13 JSON tables, a map mask PNG,
six small JPEG camera images per sample (each camera a flat colour of its own), a LIDAR_TOP file and
ten annotated objects, one per nuScenes detection class, each seen in every sample and moving at a
constant global velocity (so the devkit's velocity estimate is exact). Attributes are those that
BEVFormer's output rule assigns for the object's speed, so a prediction that copies the box also
gets the attribute right. Optionally a CAN-bus ``scene-0103_pose.json`` (the expansion's format).

The geometry is plain numpy, written independently of ``common.datasets.nuscenes`` so that tests can
compute expected projections from :class:`FixtureInfo` on their own:

- the ego drives at 10 m/s along its heading, which starts at 0.3 rad and turns at 0.1 rad/s;
- LIDAR_TOP sits at (0.94, 0, 1.84) in the ego frame, rotated -90 deg in yaw (as in nuScenes:
  x to the right, y forward);
- each camera looks horizontally along its yaw in the ego frame, 1.5 m up, with a pinhole
  intrinsic (fx = fy = 20, cx = W/2, cy = H/2) for the W x H images; camera ``sample_data``
  timestamps are offset from the LiDAR's by a few tens of milliseconds, each with its own ego pose.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCENE_NAME = "scene-0103"  # a scene of the devkit's mini_val split
VERSION = "v1.0-mini"
CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
CAMERA_YAW_DEG = {
    "CAM_FRONT": 0.0,
    "CAM_FRONT_RIGHT": -55.0,
    "CAM_FRONT_LEFT": 55.0,
    "CAM_BACK": 180.0,
    "CAM_BACK_LEFT": 110.0,
    "CAM_BACK_RIGHT": -110.0,
}
CAMERA_DT_US = {  # camera sample_data timestamp minus the LiDAR's
    "CAM_FRONT": 12_000,
    "CAM_FRONT_RIGHT": 20_000,
    "CAM_FRONT_LEFT": 4_000,
    "CAM_BACK": -30_000,
    "CAM_BACK_LEFT": -22_000,
    "CAM_BACK_RIGHT": 38_000,
}
# RGB colour of each camera's flat image
CAMERA_RGB = {cam: (20 + 35 * i, 200 - 25 * i, 60 + 20 * i) for i, cam in enumerate(CAMERAS)}
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_YAW = -math.pi / 2
CAMERA_HEIGHT = 1.5
FOCAL = 20.0
T0_US = 1_533_151_603_547_590
SAMPLE_DT_US = 500_000
EGO_SPEED = 10.0  # m/s along the heading
EGO_YAW0 = 0.3
EGO_YAW_RATE = 0.1  # rad/s
EGO_START = (400.0, 1100.0, 0.0)

ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)


@dataclass(frozen=True)
class ObjectSpec:
    """One annotated object: detection class, its nuScenes category, motion and attribute."""

    detection_name: str
    category: str
    offset: tuple[float, float]  # start position relative to the first ego position, global x/y
    z: float
    size: tuple[float, float, float]  # w, l, h
    yaw: float  # global heading of the length axis
    velocity: tuple[float, float]  # global, m/s
    attribute: str  # "" for none


OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec(
        "car", "vehicle.car", (12.0, 3.0), 0.9, (1.9, 4.6, 1.7), 0.3, (6.0, 2.0), "vehicle.moving"
    ),
    ObjectSpec(
        "truck",
        "vehicle.truck",
        (20.0, -6.0),
        1.5,
        (2.5, 7.0, 3.0),
        1.2,
        (0.0, 0.0),
        "vehicle.parked",
    ),
    ObjectSpec(
        "construction_vehicle",
        "vehicle.construction",
        (-14.0, 10.0),
        1.6,
        (2.8, 6.5, 3.2),
        -0.7,
        (0.0, 0.0),
        "vehicle.parked",
    ),
    ObjectSpec(
        "bus",
        "vehicle.bus.rigid",
        (28.0, 12.0),
        1.8,
        (2.9, 11.0, 3.5),
        0.4,
        (0.0, 0.0),
        "vehicle.stopped",
    ),
    ObjectSpec(
        "trailer",
        "vehicle.trailer",
        (-22.0, -12.0),
        1.7,
        (2.6, 10.0, 3.6),
        2.0,
        (0.0, 0.0),
        "vehicle.parked",
    ),
    ObjectSpec(
        "barrier", "movable_object.barrier", (6.0, -8.0), 0.5, (2.5, 0.5, 1.0), 0.1, (0.0, 0.0), ""
    ),
    ObjectSpec(
        "motorcycle",
        "vehicle.motorcycle",
        (-6.0, 14.0),
        0.7,
        (0.8, 2.1, 1.5),
        -2.5,
        (-3.0, 1.0),
        "cycle.with_rider",
    ),
    ObjectSpec(
        "bicycle",
        "vehicle.bicycle",
        (2.0, 18.0),
        0.6,
        (0.6, 1.8, 1.3),
        1.5,
        (0.0, 0.0),
        "cycle.without_rider",
    ),
    ObjectSpec(
        "pedestrian",
        "human.pedestrian.adult",
        (-8.0, -4.0),
        0.9,
        (0.7, 0.7, 1.8),
        3.0,
        (1.2, 0.5),
        "pedestrian.moving",
    ),
    ObjectSpec(
        "traffic_cone",
        "movable_object.trafficcone",
        (10.0, -16.0),
        0.4,
        (0.4, 0.4, 0.8),
        0.0,
        (0.0, 0.0),
        "",
    ),
)


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def yaw_quaternion(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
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


def quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid(translation, rotation_q) -> np.ndarray:
    """4x4 matrix of a pose given as translation and (w, x, y, z) quaternion."""
    m = np.eye(4)
    m[:3, :3] = quat_matrix(np.asarray(rotation_q, dtype=np.float64))
    m[:3, 3] = translation
    return m


# camera axes (x right, y down, z forward) in the ego frame of a camera looking along ego +x
_CAM_BASE_Q = np.array([0.5, -0.5, 0.5, -0.5])


@dataclass(frozen=True)
class Pose:
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # w, x, y, z

    def matrix(self) -> np.ndarray:
        return rigid(self.translation, self.rotation)


def ego_pose_at(t_us: int) -> Pose:
    """The ego's global pose at time ``t_us`` (constant speed, constant yaw rate)."""
    t = (t_us - T0_US) * 1e-6
    yaw = EGO_YAW0 + EGO_YAW_RATE * t
    if EGO_YAW_RATE == 0:
        dx, dy = EGO_SPEED * t * math.cos(EGO_YAW0), EGO_SPEED * t * math.sin(EGO_YAW0)
    else:
        r = EGO_SPEED / EGO_YAW_RATE
        dx = r * (math.sin(yaw) - math.sin(EGO_YAW0))
        dy = -r * (math.cos(yaw) - math.cos(EGO_YAW0))
    trans = (EGO_START[0] + dx, EGO_START[1] + dy, EGO_START[2])
    return Pose(trans, tuple(float(v) for v in yaw_quaternion(yaw)))


@dataclass
class FixtureInfo:
    """What the generated dataroot contains, for computing expectations in tests."""

    dataroot: Path
    version: str
    scene_name: str
    scene_token: str
    image_size: tuple[int, int]  # (W, H) of the JPEGs
    sample_tokens: list[str]
    sample_timestamps_us: list[int]
    lidar_calib: Pose
    camera_calibs: dict[str, Pose]
    intrinsic: np.ndarray  # 3x3, the same for every camera
    lidar_poses: list[Pose]  # ego pose at each sample's LIDAR_TOP timestamp
    camera_poses: list[dict[str, Pose]]  # ego pose at each camera's timestamp, per sample
    camera_timestamps_us: list[dict[str, int]]
    # per sample, per object: (translation, size, rotation quaternion, velocity xy), global frame
    boxes: list[list[tuple[np.ndarray, tuple[float, float, float], np.ndarray, np.ndarray]]] = (
        field(default_factory=list)
    )
    can_bus: bool = False


def camera_calibration(cam: str) -> Pose:
    yaw = math.radians(CAMERA_YAW_DEG[cam])
    q = quat_mul(yaw_quaternion(yaw), _CAM_BASE_Q)
    pos = (1.0 * math.cos(yaw) + 1.0, 0.8 * math.sin(yaw), CAMERA_HEIGHT)
    return Pose(pos, tuple(float(v) for v in q))


def _write_jpeg(path: Path, rgb: tuple[int, int, int], size: tuple[int, int]) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, rgb).save(path, format="JPEG", quality=95)


def make_nuscenes_dataroot(
    root: Path,
    *,
    num_samples: int = 3,
    image_size: tuple[int, int] = (32, 18),
    with_can_bus: bool = False,
) -> FixtureInfo:
    """Write a one-scene nuScenes dataroot under ``root`` and describe it."""
    from PIL import Image

    root = Path(root)
    tables = root / VERSION
    tables.mkdir(parents=True, exist_ok=True)
    w_img, h_img = image_size
    intrinsic = np.array([[FOCAL, 0.0, w_img / 2], [0.0, FOCAL, h_img / 2], [0.0, 0.0, 1.0]])

    log_tok, map_tok, scene_tok = token("log"), token("map"), token("scene")
    log = [
        {
            "token": log_tok,
            "logfile": "n015-2018-08-01-16-32-59+0800",
            "vehicle": "n015",
            "date_captured": "2018-08-01",
            "location": "singapore-onenorth",
        }
    ]
    mask_rel = "maps/fixture-mask.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((8, 8), 255, np.uint8), mode="L").save(root / mask_rel)
    maps = [
        {
            "token": map_tok,
            "log_tokens": [log_tok],
            "category": "semantic_prior",
            "filename": mask_rel,
        }
    ]

    channels = ("LIDAR_TOP", *CAMERAS)
    sensor = [
        {
            "token": token("sensor", ch),
            "channel": ch,
            "modality": "lidar" if ch == "LIDAR_TOP" else "camera",
        }
        for ch in channels
    ]
    lidar_calib = Pose(LIDAR_TRANSLATION, tuple(float(v) for v in yaw_quaternion(LIDAR_YAW)))
    camera_calibs = {cam: camera_calibration(cam) for cam in CAMERAS}
    calibrated_sensor = [
        {
            "token": token("calib", "LIDAR_TOP"),
            "sensor_token": token("sensor", "LIDAR_TOP"),
            "translation": list(lidar_calib.translation),
            "rotation": list(lidar_calib.rotation),
            "camera_intrinsic": [],
        }
    ] + [
        {
            "token": token("calib", cam),
            "sensor_token": token("sensor", cam),
            "translation": list(camera_calibs[cam].translation),
            "rotation": list(camera_calibs[cam].rotation),
            "camera_intrinsic": intrinsic.tolist(),
        }
        for cam in CAMERAS
    ]

    sample_tokens = [token("sample", i) for i in range(num_samples)]
    timestamps = [T0_US + i * SAMPLE_DT_US for i in range(num_samples)]
    sample = [
        {
            "token": sample_tokens[i],
            "timestamp": timestamps[i],
            "prev": sample_tokens[i - 1] if i > 0 else "",
            "next": sample_tokens[i + 1] if i + 1 < num_samples else "",
            "scene_token": scene_tok,
        }
        for i in range(num_samples)
    ]
    scene = [
        {
            "token": scene_tok,
            "log_token": log_tok,
            "nbr_samples": num_samples,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": SCENE_NAME,
            "description": "generated test scene",
        }
    ]

    ego_pose, sample_data = [], []
    lidar_poses: list[Pose] = []
    camera_poses: list[dict[str, Pose]] = []
    camera_ts: list[dict[str, int]] = []
    for i in range(num_samples):
        cam_poses: dict[str, Pose] = {}
        cam_times: dict[str, int] = {}
        for ch in channels:
            t = timestamps[i] + (0 if ch == "LIDAR_TOP" else CAMERA_DT_US[ch])
            pose = ego_pose_at(t)
            sd_tok = token("sd", ch, i)
            ego_pose.append(
                {
                    "token": sd_tok,
                    "timestamp": t,
                    "translation": list(pose.translation),
                    "rotation": list(pose.rotation),
                }
            )
            if ch == "LIDAR_TOP":
                filename = f"samples/LIDAR_TOP/{SCENE_NAME}__LIDAR_TOP__{t}.pcd.bin"
                path = root / filename
                path.parent.mkdir(parents=True, exist_ok=True)
                np.zeros((4, 5), np.float32).tofile(path)
                fmt, width, height = "pcd", 0, 0
                lidar_poses.append(pose)
            else:
                filename = f"samples/{ch}/{SCENE_NAME}__{ch}__{t}.jpg"
                _write_jpeg(root / filename, CAMERA_RGB[ch], image_size)
                fmt, width, height = "jpg", w_img, h_img
                cam_poses[ch] = pose
                cam_times[ch] = t
            sample_data.append(
                {
                    "token": sd_tok,
                    "sample_token": sample_tokens[i],
                    "ego_pose_token": sd_tok,
                    "calibrated_sensor_token": token("calib", ch),
                    "timestamp": t,
                    "fileformat": fmt,
                    "is_key_frame": True,
                    "height": height,
                    "width": width,
                    "filename": filename,
                    "prev": token("sd", ch, i - 1) if i > 0 else "",
                    "next": token("sd", ch, i + 1) if i + 1 < num_samples else "",
                }
            )
        camera_poses.append(cam_poses)
        camera_ts.append(cam_times)

    category = []
    for k, obj in enumerate(OBJECTS):
        category.append(
            {
                "token": token("category", obj.category),
                "name": obj.category,
                "description": "",
                "index": k,
            }
        )
    attribute = [{"token": token("attribute", a), "name": a, "description": ""} for a in ATTRIBUTES]
    visibility = [
        {"token": str(v), "level": lvl, "description": ""}
        for v, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)
    ]
    instance, sample_annotation = [], []
    boxes: list[list] = [[] for _ in range(num_samples)]
    start = np.array(EGO_START[:2])
    for k, obj in enumerate(OBJECTS):
        inst_tok = token("instance", k)
        ann_toks = [token("ann", k, i) for i in range(num_samples)]
        instance.append(
            {
                "token": inst_tok,
                "category_token": token("category", obj.category),
                "nbr_annotations": num_samples,
                "first_annotation_token": ann_toks[0],
                "last_annotation_token": ann_toks[-1],
            }
        )
        for i in range(num_samples):
            t = (timestamps[i] - T0_US) * 1e-6
            xy = start + np.array(obj.offset) + np.array(obj.velocity) * t
            center = np.array([xy[0], xy[1], obj.z])
            q = yaw_quaternion(obj.yaw)
            sample_annotation.append(
                {
                    "token": ann_toks[i],
                    "sample_token": sample_tokens[i],
                    "instance_token": inst_tok,
                    "visibility_token": "4",
                    "attribute_tokens": [token("attribute", obj.attribute)]
                    if obj.attribute
                    else [],
                    "translation": center.tolist(),
                    "size": list(obj.size),
                    "rotation": q.tolist(),
                    "prev": ann_toks[i - 1] if i > 0 else "",
                    "next": ann_toks[i + 1] if i + 1 < num_samples else "",
                    "num_lidar_pts": 25,
                    "num_radar_pts": 0,
                }
            )
            boxes[i].append((center, obj.size, q, np.array(obj.velocity, dtype=np.float64)))

    for name, rows in {
        "category": category,
        "attribute": attribute,
        "visibility": visibility,
        "instance": instance,
        "sensor": sensor,
        "calibrated_sensor": calibrated_sensor,
        "ego_pose": ego_pose,
        "log": log,
        "scene": scene,
        "sample": sample,
        "sample_data": sample_data,
        "sample_annotation": sample_annotation,
        "map": maps,
    }.items():
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=1))

    if with_can_bus:
        _write_can_bus(root, timestamps)

    return FixtureInfo(
        dataroot=root,
        version=VERSION,
        scene_name=SCENE_NAME,
        scene_token=scene_tok,
        image_size=image_size,
        sample_tokens=sample_tokens,
        sample_timestamps_us=timestamps,
        lidar_calib=lidar_calib,
        camera_calibs=camera_calibs,
        intrinsic=intrinsic,
        lidar_poses=lidar_poses,
        camera_poses=camera_poses,
        camera_timestamps_us=camera_ts,
        boxes=boxes,
        can_bus=with_can_bus,
    )


def can_pose_message(t_us: int) -> dict:
    """The CAN-bus ``pose`` message at ``t_us``: distinct, recognisable values per field."""
    pose = ego_pose_at(t_us)
    k = (t_us - T0_US) * 1e-6
    return {
        "accel": [0.1 + k, -0.2, 9.8],
        "orientation": list(pose.rotation),
        "pos": list(pose.translation),
        "rotation_rate": [0.01, -0.02, EGO_YAW_RATE],
        "utime": t_us,
        "vel": [EGO_SPEED + k, 0.05, 0.0],
    }


def _write_can_bus(root: Path, timestamps: list[int]) -> None:
    """``can_bus/scene-0103_pose.json``: pose messages at 50 Hz covering the scene."""
    can_dir = root / "can_bus"
    can_dir.mkdir(parents=True, exist_ok=True)
    first, last = timestamps[0] - 100_000, timestamps[-1] + 100_000
    times = range(first + 7_000, last, 20_000)  # offset so no message falls on a sample time
    (can_dir / f"{SCENE_NAME}_pose.json").write_text(
        json.dumps([can_pose_message(t) for t in times])
    )
