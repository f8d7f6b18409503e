"""The nuScenes tables of a rendered world, and the files beside them.

Tokens are 32 hex digits of an MD5 over ``(world seed, kind, key...)``, so the same seed and options
give the same tables byte for byte. Everything a scene contributes is computed in the worker that
rendered it (:func:`scene_rows`) and the parent joins the scenes in order (:func:`write_tables`).

Frames and times:
- every sensor of a key frame fires at the sample's timestamp (the world renders all six cameras
  at one instant), and each sample_data has its own ego_pose record at that time;
- ego poses lie on the ground (z = 0) with the heading as a yaw quaternion;
- annotations are boxes in the global frame (centre, (w, l, h), yaw quaternion), linked per
  instance by ``prev``/``next`` over the key frames in which the agent is within 65 m of the ego;
- LIDAR_TOP sample_data point to empty ``.pcd.bin`` files: the world has no LiDAR points, and the
  devkit never reads them for detection.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from common.world.agents import ATTRIBUTES, CLASSES, VISIBILITY_LEVELS, visibility_token
from common.world.city import JUNCTION, KERB
from common.world.rig import LIDAR_TOP, SENSORS, intrinsic_for, yaw_quaternion
from common.world.scene import Scene

TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
LOCATION = "bevsplit-city"
MAP_RESOLUTION = 0.5  # m per pixel of the map mask (nuScenes' masks use 0.1)
CAN_RATE_HZ = 50


def token(seed: int, *parts: object) -> str:
    return hashlib.md5("/".join(map(str, ("bevsplit-world", seed, *parts))).encode()).hexdigest()


def _floats(v, nd: int = 6) -> list[float]:
    return [round(float(x), nd) for x in v]


def static_rows(seed: int, size_hw) -> dict[str, list[dict[str, Any]]]:
    """The tables that do not depend on the scenes: sensors, calibration, categories, ..."""
    sensor = [
        {"token": token(seed, "sensor", s.channel), "channel": s.channel, "modality": s.modality}
        for s in SENSORS
    ]
    calibrated = []
    for s in SENSORS:
        k = intrinsic_for(s, size_hw).tolist() if s.intrinsic is not None else []
        calibrated.append(
            {
                "token": token(seed, "calib", s.channel),
                "sensor_token": token(seed, "sensor", s.channel),
                "translation": list(s.translation),
                "rotation": list(s.rotation),
                "camera_intrinsic": k,
            }
        )
    category = [
        {
            "token": token(seed, "category", spec.category),
            "name": spec.category,
            "description": f"bevsplit world: {spec.name}",
            "index": i,
        }
        for i, spec in enumerate(CLASSES.values())
    ]
    attribute = [
        {"token": token(seed, "attribute", a), "name": a, "description": ""} for a in ATTRIBUTES
    ]
    visibility = [
        {"token": str(i), "level": lvl, "description": f"visible fraction {lvl[1:]} %"}
        for i, (lvl, _) in enumerate(VISIBILITY_LEVELS, start=1)
    ]
    log = [
        {
            "token": token(seed, "log"),
            "logfile": f"bevsplit-world-seed{seed}",
            "vehicle": "bevsplit-ego",
            "date_captured": "2023-11-14",
            "location": LOCATION,
        }
    ]
    maps = [
        {
            "token": token(seed, "map"),
            "log_tokens": [token(seed, "log")],
            "category": "semantic_prior",
            "filename": f"maps/{token(seed, 'map')}.png",
        }
    ]
    return {
        "sensor": sensor,
        "calibrated_sensor": calibrated,
        "category": category,
        "attribute": attribute,
        "visibility": visibility,
        "log": log,
        "map": maps,
    }


def image_name(scene: Scene, channel: str, k: int) -> str:
    t = int(scene.timestamps_us[k])
    ext = "pcd.bin" if channel == LIDAR_TOP.channel else "jpg"
    return f"samples/{channel}/{scene.name}__{channel}__{t}.{ext}"


def scene_rows(
    seed: int, scene: Scene, size_hw, pixels: np.ndarray, visible: np.ndarray
) -> dict[str, list[dict[str, Any]]]:
    """The rows one scene adds: scene, samples, sample_data, ego poses, instances, annotations.

    ``pixels[k, i]`` is agent i's visible pixel count at key frame k (six cameras), ``visible[k, i]``
    its visible fraction.
    """
    h, w = size_hw
    n = scene.num_samples
    stoks = [token(seed, "sample", scene.index, k) for k in range(n)]
    rows: dict[str, list[dict[str, Any]]] = {
        t: []
        for t in ("scene", "sample", "sample_data", "ego_pose", "instance", "sample_annotation")
    }
    rows["scene"].append(
        {
            "token": token(seed, "scene", scene.index),
            "log_token": token(seed, "log"),
            "nbr_samples": n,
            "first_sample_token": stoks[0],
            "last_sample_token": stoks[-1],
            "name": scene.name,
            "description": f"bevsplit world, seed {seed}, scene {scene.index}",
        }
    )
    anns_by_sample: list[list[str]] = [[] for _ in range(n)]
    for a in scene.agents:
        frames = [k for k in range(n) if np.hypot(*(a.xy[k] - scene.ego_xy[k])) <= 65.0]
        if not frames:
            continue
        atoks = [token(seed, "ann", scene.index, a.index, k) for k in frames]
        inst = token(seed, "instance", scene.index, a.index)
        rows["instance"].append(
            {
                "token": inst,
                "category_token": token(seed, "category", a.category),
                "nbr_annotations": len(frames),
                "first_annotation_token": atoks[0],
                "last_annotation_token": atoks[-1],
            }
        )
        for j, k in enumerate(frames):
            attr = a.attribute(k)
            rows["sample_annotation"].append(
                {
                    "token": atoks[j],
                    "sample_token": stoks[k],
                    "instance_token": inst,
                    "visibility_token": visibility_token(float(visible[k, a.index])),
                    "attribute_tokens": [token(seed, "attribute", attr)] if attr else [],
                    "translation": _floats(a.centre(k)),
                    "size": list(a.size),
                    "rotation": _floats(yaw_quaternion(float(a.yaw[k])), 8),
                    "prev": atoks[j - 1] if j > 0 else "",
                    "next": atoks[j + 1] if j + 1 < len(frames) else "",
                    "num_lidar_pts": int(pixels[k, a.index]),
                    "num_radar_pts": 0,
                }
            )
            anns_by_sample[k].append(atoks[j])
    for k in range(n):
        t = int(scene.timestamps_us[k])
        rows["sample"].append(
            {
                "token": stoks[k],
                "timestamp": t,
                "prev": stoks[k - 1] if k > 0 else "",
                "next": stoks[k + 1] if k + 1 < n else "",
                "scene_token": token(seed, "scene", scene.index),
            }
        )
        for s in SENSORS:
            sd = token(seed, "sd", scene.index, s.channel, k)
            rows["ego_pose"].append(
                {
                    "token": sd,
                    "timestamp": t,
                    "translation": _floats([*scene.ego_xy[k], 0.0]),
                    "rotation": _floats(yaw_quaternion(float(scene.ego_yaw[k])), 8),
                }
            )
            cam = s.intrinsic is not None
            rows["sample_data"].append(
                {
                    "token": sd,
                    "sample_token": stoks[k],
                    "ego_pose_token": sd,
                    "calibrated_sensor_token": token(seed, "calib", s.channel),
                    "timestamp": t,
                    "fileformat": "jpg" if cam else "pcd",
                    "is_key_frame": True,
                    "height": h if cam else 0,
                    "width": w if cam else 0,
                    "filename": image_name(scene, s.channel, k),
                    "prev": token(seed, "sd", scene.index, s.channel, k - 1) if k > 0 else "",
                    "next": token(seed, "sd", scene.index, s.channel, k + 1) if k + 1 < n else "",
                }
            )
    return rows


def can_bus_messages(scene: Scene) -> list[dict[str, Any]]:
    """The CAN-bus expansion's ``pose`` messages at 50 Hz over the scene (ego frame motion)."""
    t0 = int(scene.timestamps_us[0]) - 200_000
    t1 = int(scene.timestamps_us[-1]) + 200_000
    times = np.arange(t0, t1, 1_000_000 // CAN_RATE_HZ, dtype=np.int64)
    pos, yaw, v = scene.ego_state(times)
    dt = 1.0 / CAN_RATE_HZ
    yaw_rate = np.gradient(np.unwrap(yaw), dt)
    accel = np.gradient(v, dt)
    out = []
    for i, t in enumerate(times):
        out.append(
            {
                "utime": int(t),
                "pos": _floats([pos[i, 0], pos[i, 1], 0.0]),
                "orientation": _floats(yaw_quaternion(float(yaw[i])), 8),
                "vel": _floats([v[i], 0.0, 0.0]),
                "accel": _floats([accel[i], v[i] * yaw_rate[i], 9.81]),
                "rotation_rate": _floats([0.0, 0.0, yaw_rate[i]]),
            }
        )
    return out


def write_json(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=0, sort_keys=True))


def write_tables(folder: Path, tables: dict[str, list[dict[str, Any]]]) -> None:
    for name in TABLES:
        write_json(folder / f"{name}.json", tables.get(name, []))


def map_mask(city) -> np.ndarray:
    """The drivable area (roads and junctions) as a uint8 mask, 255 on the road, row 0 north."""
    w = int(np.ceil(city.extent[0] / MAP_RESOLUTION))
    h = int(np.ceil(city.extent[1] / MAP_RESOLUTION))
    mask = np.zeros((h, w), np.uint8)
    for edge in city.edges.values():
        pts = edge.centre.points
        for p in pts[::2]:
            c0 = int((p[0] - KERB) / MAP_RESOLUTION), int((p[0] + KERB) / MAP_RESOLUTION)
            r0 = int((p[1] - KERB) / MAP_RESOLUTION), int((p[1] + KERB) / MAP_RESOLUTION)
            mask[max(r0[0], 0) : r0[1], max(c0[0], 0) : c0[1]] = 255
    for node in city.nodes:
        x, y = city.node_xy(node)
        c = slice(int((x - JUNCTION) / MAP_RESOLUTION), int((x + JUNCTION) / MAP_RESOLUTION))
        r = slice(int((y - JUNCTION) / MAP_RESOLUTION), int((y + JUNCTION) / MAP_RESOLUTION))
        mask[r, c] = 255
    return mask[::-1].copy()
