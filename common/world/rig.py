"""The sensor rig: nuScenes' six cameras and its LIDAR_TOP, as calibrated on its Singapore car.

The numbers are the ``calibrated_sensor`` records of nuScenes' Singapore car ``n015`` (its logs in
v1.0-mini and v1.0-trainval carry these values; facts of the dataset): translations in
metres in the ego frame (x forward, y left, z up, origin at the rear axle on the ground), rotations
as (w, x, y, z) quaternions of the sensor's axes in the ego frame (camera: x right, y down,
z forward; LIDAR_TOP: x right, y forward, z up), intrinsics for 1600x900 images.

:func:`intrinsic_for` scales an intrinsic to another image size (the image is the 1600x900 one
resized, so ``fx, cx`` scale with the width and ``fy, cy`` with the height).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FULL_SIZE = (900, 1600)  # (H, W) of nuScenes' camera images


@dataclass(frozen=True)
class Sensor:
    """One sensor's calibration: its channel, pose in the ego frame and (cameras) intrinsic."""

    channel: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # w, x, y, z
    intrinsic: tuple[tuple[float, float, float], ...] | None = None  # 3x3 at 1600x900

    @property
    def modality(self) -> str:
        return "camera" if self.intrinsic is not None else "lidar"


def _k(f: float, cx: float, cy: float) -> tuple[tuple[float, float, float], ...]:
    return ((f, 0.0, cx), (0.0, f, cy), (0.0, 0.0, 1.0))


CAMERAS: tuple[Sensor, ...] = (
    Sensor(
        "CAM_FRONT",
        (1.70079118954, 0.0159456324149, 1.51095763913),
        (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
        _k(1266.417203046554, 816.2670197447984, 491.50706579294757),
    ),
    Sensor(
        "CAM_FRONT_RIGHT",
        (1.5508477543, -0.493404796419, 1.49574800619),
        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
        _k(1260.8474446004698, 807.968244525554, 495.3344268742088),
    ),
    Sensor(
        "CAM_FRONT_LEFT",
        (1.52387798135, 0.494631336551, 1.50932822144),
        (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
        _k(1272.5979470598488, 826.6154927353808, 479.75165386361925),
    ),
    Sensor(
        "CAM_BACK",
        (0.0283260309358, 0.00345136761476, 1.57910346144),
        (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
        _k(809.2209905677063, 829.2196003259838, 481.77842384512485),
    ),
    Sensor(
        "CAM_BACK_LEFT",
        (1.03569100218, 0.484795032713, 1.59097014818),
        (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
        _k(1256.7414812095406, 792.1125740759628, 492.7757465151356),
    ),
    Sensor(
        "CAM_BACK_RIGHT",
        (1.0148780988, -0.480568219723, 1.56239545128),
        (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
        _k(1259.5137405846733, 807.2529053838625, 501.19579884916527),
    ),
)
LIDAR_TOP = Sensor(
    "LIDAR_TOP",
    (0.943713, 0.0, 1.84023),
    (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817),
)
SENSORS: tuple[Sensor, ...] = (LIDAR_TOP, *CAMERAS)
CAMERA_NAMES: tuple[str, ...] = tuple(c.channel for c in CAMERAS)


def intrinsic_for(camera: Sensor, size_hw: tuple[int, int]) -> np.ndarray:
    """The camera's 3x3 intrinsic for images of ``size_hw`` (the 1600x900 image resized)."""
    if camera.intrinsic is None:
        raise ValueError(f"{camera.channel} is not a camera")
    h, w = size_hw
    s = np.diag([w / FULL_SIZE[1], h / FULL_SIZE[0], 1.0])
    return s @ np.asarray(camera.intrinsic, dtype=np.float64)


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation by ``yaw`` about z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def pose_matrix(translation, rotation) -> np.ndarray:
    """4x4 transform of a (translation, (w, x, y, z)) pose."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = translation
    return m


def sensor_matrix(sensor: Sensor) -> np.ndarray:
    """4x4 sensor -> ego transform."""
    return pose_matrix(sensor.translation, sensor.rotation)
