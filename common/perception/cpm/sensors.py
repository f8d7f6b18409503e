"""The sensors a CPM describes: bevsplit's six nuScenes-layout cameras.

Each camera is described in the sensor information container with a radial perception region
(range and horizontal opening angles). The yaw of a camera's optical axis is counter-clockwise from
the ego x axis (forward), in degrees; its horizontal field of view is centred on that axis. The
layout is nuScenes' (front at 0, front-left +55, front-right -55, back-left +110, back-right -110,
back 180 degrees; about 70 degrees of horizontal field of view, 110 for the back camera) and the
range is BEVFormer's perception range (51.2 m).
"""

from __future__ import annotations

from dataclasses import dataclass

SENSOR_TYPE_MONOVIDEO = 3


@dataclass(frozen=True)
class CameraSensor:
    sensor_id: int  # Identifier1B, unique in the CPM
    name: str
    yaw_deg: float  # optical axis, CCW from ego x
    hfov_deg: float
    range_m: float
    sensor_type: int = SENSOR_TYPE_MONOVIDEO


NUSCENES_CAMERAS: tuple[CameraSensor, ...] = (
    CameraSensor(1, "CAM_FRONT", 0.0, 70.0, 51.2),
    CameraSensor(2, "CAM_FRONT_RIGHT", -55.0, 70.0, 51.2),
    CameraSensor(3, "CAM_FRONT_LEFT", 55.0, 70.0, 51.2),
    CameraSensor(4, "CAM_BACK", 180.0, 110.0, 51.2),
    CameraSensor(5, "CAM_BACK_LEFT", 110.0, 70.0, 51.2),
    CameraSensor(6, "CAM_BACK_RIGHT", -110.0, 70.0, 51.2),
)
