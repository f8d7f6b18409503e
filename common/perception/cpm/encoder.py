"""Detections in the ego frame + the originating station's state -> CPM bytes (UPER).

Frames. Detections are in the ego frame (x forward, y left, z up; yaw counter-clockwise from x).
The CPM's perceived objects are relative to the reference position in x East, y North, z up
(TS 103 324). With the station heading ``psi`` (degrees from North, clockwise; 0 = North, 90 = East)
the ego x axis points to (East, North) = (sin psi, cos psi) and the ego y axis (left) to
(-cos psi, sin psi), so

    east  = x sin(psi) - y cos(psi)        north = x cos(psi) + y sin(psi)

and the same for velocities. An object's ``zAngle`` is counter-clockwise from East (right-hand rule
about z), i.e. ``90 - psi + yaw``. The encoder first rounds the heading to the 0.1 degree it sends
in the originating vehicle container and rotates with that value, so a receiver that rotates back
with the received heading recovers the ego frame within the coordinate resolution.

Everything the model can output encodes: values beyond a range take the out-of-range code, NaN the
unavailable code (see :mod:`common.perception.cpm.values`); a box whose x or y is NaN cannot be placed and is
left out (``numberOfPerceivedObjects`` still counts it). The model gives no uncertainties, so every
position, velocity, angle and dimension confidence is sent as unavailable; the score becomes the
classification confidence (percent) and the object perception quality (0..15).

Segmentation (TS 103 324, message segmentation): more than ``max_objects`` boxes (at most 255), or a
message above ``max_bytes``, is split into up to 8 segments, each a complete CPM with the same
reference time and a ``MessageSegmentationInfo`` (totalMsgNo, thisMsgNo). Every segment carries the
management and originating vehicle containers (a receiver needs the heading); the first one also
carries the sensor information container. If the boxes do not fit in 8 segments, the lowest-scoring
ones are left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.perception.cpm import values as v
from common.perception.cpm.classes import (
    CLASS_KIND_BY_LABEL,
    CLASS_VALUE_BY_LABEL,
    CLASS_VRU_KIND_BY_LABEL,
)
from common.perception.cpm.errors import CpmEncodeError
from common.perception.cpm.sensors import NUSCENES_CAMERAS, CameraSensor
from common.perception.cpm.spec import cpm_spec
from common.perception.cpm.station import StationState
from common.perception.cpm.timestamp import timestamp_its
from common.perception.cpm.uper_objects import ObjectCodes, encode_container, object_bit_lengths
from common.perception.detections import Detections

PROTOCOL_VERSION = 2
MESSAGE_ID_CPM = 14
CONTAINER_ORIGINATING_VEHICLE = 1
CONTAINER_SENSOR_INFORMATION = 3
CONTAINER_PERCEIVED_OBJECTS = 5
MAX_OBJECTS_PER_MESSAGE = 255
MAX_SEGMENTS = 8
MAX_OBJECT_ID = 65535
_COORD_LIMIT_M = 1e7  # infinities are clipped here before rotating (then out of range)


def heading_code(station: StationState) -> int:
    """The Wgs84AngleValue (0.1 degree, 0..3599) the CPM carries for the station's heading."""
    return int(v.angle_codes(np.array([station.heading_deg]))[0])


def ego_to_enu(x: np.ndarray, y: np.ndarray, heading_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate ego-frame (x forward, y left) vectors to (east, north); heading from North, CW."""
    psi = math.radians(heading_deg)
    s, c = math.sin(psi), math.cos(psi)
    return x * s - y * c, x * c + y * s


def enu_to_ego(
    east: np.ndarray, north: np.ndarray, heading_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`ego_to_enu`."""
    psi = math.radians(heading_deg)
    s, c = math.sin(psi), math.cos(psi)
    return east * s + north * c, -east * c + north * s


@dataclass(frozen=True)
class _Objects:
    """The codes of the boxes that can be placed (input order), their scores, the input count."""

    codes: ObjectCodes
    scores: np.ndarray
    total: int


def perceived_objects(
    detections: Detections,
    heading_deg: float,
    *,
    object_ids: Sequence[int] | np.ndarray | None = None,
    measurement_delta_ms: float = 0.0,
) -> _Objects:
    """The PerceivedObject codes of ``detections`` for a station heading (already 0.1-degree)."""
    n = len(detections)
    if object_ids is None:
        ids = np.arange(n, dtype=np.int64) % (MAX_OBJECT_ID + 1)
    else:
        ids = np.asarray(object_ids)
        if ids.shape != (n,):
            raise CpmEncodeError(f"object_ids has shape {ids.shape}, expected ({n},)")
        if n and (
            not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0 or ids.max() > MAX_OBJECT_ID
        ):
            raise CpmEncodeError(f"object_ids must be integers in 0..{MAX_OBJECT_ID}")
        ids = ids.astype(np.int64)
    centers = np.asarray(detections.centers, dtype=np.float64)
    keep = np.flatnonzero(~np.isnan(centers[:, 0]) & ~np.isnan(centers[:, 1]))
    c = np.clip(centers[keep], -_COORD_LIMIT_M, _COORD_LIMIT_M)
    east, north = ego_to_enu(c[:, 0], c[:, 1], heading_deg)
    vel = np.clip(np.asarray(detections.velocity, dtype=np.float64)[keep], -1e6, 1e6)
    ve, vn = ego_to_enu(vel[:, 0], vel[:, 1], heading_deg)
    yaw = np.asarray(detections.yaw, dtype=np.float64)[keep]
    finite_yaw = np.isfinite(yaw)
    yaw_deg = np.full(yaw.shape, np.nan)
    yaw_deg[finite_yaw] = np.degrees(np.mod(yaw[finite_yaw], 2 * math.pi))
    sizes = np.asarray(detections.sizes, dtype=np.float64)[keep]
    scores = np.asarray(detections.scores, dtype=np.float64)[keep]
    labels = np.asarray(detections.labels, dtype=np.int64)[keep]
    if labels.size and (labels.min() < 0 or labels.max() >= len(CLASS_KIND_BY_LABEL)):
        bad = labels[(labels < 0) | (labels >= len(CLASS_KIND_BY_LABEL))][0]
        raise CpmEncodeError(f"label index {bad} outside 0..{len(CLASS_KIND_BY_LABEL) - 1}")
    codes = ObjectCodes(
        object_id=ids[keep],
        delta_time=v.delta_time_code(measurement_delta_ms),
        x=v.coordinate_codes(east),
        y=v.coordinate_codes(north),
        z=v.coordinate_codes(c[:, 2]),
        z_present=~np.isnan(c[:, 2]),
        vx=v.velocity_codes(ve),
        vy=v.velocity_codes(vn),
        z_angle=v.angle_codes(90.0 - heading_deg + yaw_deg),
        dim_z=v.dimension_codes(sizes[:, 2]),  # height
        dim_y=v.dimension_codes(sizes[:, 0]),  # width
        dim_x=v.dimension_codes(sizes[:, 1]),  # length, along the box heading
        quality=v.quality_codes(scores),
        class_kind=CLASS_KIND_BY_LABEL[labels],
        class_vru_kind=CLASS_VRU_KIND_BY_LABEL[labels],
        class_value=CLASS_VALUE_BY_LABEL[labels],
        class_confidence=v.confidence_level_codes(scores),
        coordinate_confidence=v.COORD_CONFIDENCE_UNAVAILABLE,
        speed_confidence=v.SPEED_CONFIDENCE_UNAVAILABLE,
        angle_confidence=v.ANGLE_CONFIDENCE_UNAVAILABLE,
        dimension_confidence=v.DIM_CONFIDENCE_UNAVAILABLE,
    )
    return _Objects(codes=codes, scores=scores, total=n)


def _management(station: StationState, segment: tuple[int, int] | None) -> dict[str, Any]:
    orientation = station.position_semi_major_orientation_deg
    container: dict[str, Any] = {
        "referenceTime": timestamp_its(station.reference_time),
        "referencePosition": {
            "latitude": v.latitude_code(station.latitude_deg),
            "longitude": v.longitude_code(station.longitude_deg),
            "positionConfidenceEllipse": {
                "semiMajorConfidence": v.semi_axis_code(station.position_semi_major_m),
                "semiMinorConfidence": v.semi_axis_code(station.position_semi_minor_m),
                "semiMajorOrientation": v.ANGLE_UNAVAILABLE
                if orientation is None
                else int(v.angle_codes(np.array([orientation]))[0]),
            },
            "altitude": {
                "altitudeValue": v.altitude_code(station.altitude_m),
                "altitudeConfidence": v.altitude_confidence_code(station.altitude_confidence_m),
            },
        },
    }
    if segment is not None:
        container["segmentationInfo"] = {"totalMsgNo": segment[0], "thisMsgNo": segment[1]}
    return container


def _sensor_information(
    sensors: Sequence[CameraSensor], heading_deg: float
) -> list[dict[str, Any]]:
    out = []
    for s in sensors:
        start = 90.0 - heading_deg + s.yaw_deg - s.hfov_deg / 2.0
        a0, a1 = v.angle_codes(np.array([start, start + s.hfov_deg])).tolist()
        out.append(
            {
                "sensorId": s.sensor_id,
                "sensorType": s.sensor_type,
                "perceptionRegionShape": (
                    "radial",
                    {
                        "range": int(np.clip(round(s.range_m * 10), 0, 4095)),
                        "horizontalOpeningAngleStart": a0,
                        "horizontalOpeningAngleEnd": a1,
                    },
                ),
                "shadowingApplies": True,
            }
        )
    return out


class _Builder:
    """Encodes containers and whole messages for one station state."""

    def __init__(self, station: StationState, sensors: Sequence[CameraSensor], total: int):
        self.spec = cpm_spec()
        self.station = station
        self.heading = heading_code(station) / 10.0
        vehicle = {
            "orientationAngle": {
                "value": heading_code(station),
                "confidence": v.wgs84_confidence_code(station.heading_confidence_deg),
            }
        }
        self.vehicle_bytes = self._enc("OriginatingVehicleContainer", vehicle)
        self.sensor_bytes = (
            self._enc("SensorInformationContainer", _sensor_information(sensors, self.heading))
            if sensors
            else None
        )
        self.number_of_objects = min(total, MAX_OBJECTS_PER_MESSAGE)

    def _enc(self, type_name: str, value: Any) -> bytes:
        return self.spec.encode(type_name, value, check_constraints=False)

    def message(
        self, objects: ObjectCodes, segment: tuple[int, int] | None, with_sensors: bool
    ) -> bytes:
        containers = [
            {"containerId": CONTAINER_ORIGINATING_VEHICLE, "containerData": self.vehicle_bytes}
        ]
        if with_sensors and self.sensor_bytes is not None:
            containers.append(
                {"containerId": CONTAINER_SENSOR_INFORMATION, "containerData": self.sensor_bytes}
            )
        containers.append(
            {
                "containerId": CONTAINER_PERCEIVED_OBJECTS,
                "containerData": encode_container(objects, self.number_of_objects),
            }
        )
        cpm = {
            "header": {
                "protocolVersion": PROTOCOL_VERSION,
                "messageId": MESSAGE_ID_CPM,
                "stationId": self.station.station_id,
            },
            "payload": {
                "managementContainer": _management(self.station, segment),
                "cpmContainers": containers,
            },
        }
        return self._enc("CollectivePerceptionMessage", cpm)


def _pack(bits: np.ndarray, budget_first: int, budget_rest: int, max_objects: int) -> list[int]:
    """Greedy next-fit: the number of objects in each segment (at least one object each).

    A segment's objects fit when the container (18 bits of counts plus the objects' bits, padded to
    octets) grows by at most the budget over the empty container (3 octets).
    """
    counts: list[int] = []
    used, count = 0, 0
    limit = 8 * (budget_first + 3) - 18
    for size in bits.tolist():
        if count and (count >= max_objects or used + size > limit):
            counts.append(count)
            used, count, limit = 0, 0, 8 * (budget_rest + 3) - 18
        used += size
        count += 1
    if count or not counts:
        counts.append(count)
    return counts


def encode_cpm(
    detections: Detections,
    station: StationState,
    *,
    object_ids: Sequence[int] | np.ndarray | None = None,
    measurement_delta_ms: float = 0.0,
    sensors: Sequence[CameraSensor] = NUSCENES_CAMERAS,
    max_bytes: int | None = None,
    max_objects: int = MAX_OBJECTS_PER_MESSAGE,
) -> list[bytes]:
    """Encode ``detections`` seen by ``station`` as one CPM or several segments (UPER bytes each).

    ``object_ids`` (one per box, 0..65535) keep a track's id stable across messages; by default a
    box's id is its index. ``measurement_delta_ms`` is the detections' time minus the reference
    time. ``max_bytes`` caps each segment's size; ``max_objects`` (1..255) caps the boxes per
    segment.
    """
    if not 1 <= max_objects <= MAX_OBJECTS_PER_MESSAGE:
        raise CpmEncodeError(f"max_objects={max_objects} outside 1..{MAX_OBJECTS_PER_MESSAGE}")
    if not isinstance(detections, Detections):
        raise CpmEncodeError(f"detections must be a Detections, got {type(detections).__name__}")
    builder = _Builder(station, sensors, len(detections))
    objs = perceived_objects(
        detections,
        builder.heading,
        object_ids=object_ids,
        measurement_delta_ms=measurement_delta_ms,
    )
    codes = objs.codes
    n = len(codes)
    if n <= max_objects:
        single = builder.message(codes, None, True)
        if max_bytes is None or len(single) <= max_bytes:
            return [single]
    bits = object_bit_lengths(codes)
    if max_bytes is None:
        bits = np.zeros(n, dtype=np.int64)
        budget_first = budget_rest = 1 << 30
    else:
        empty = codes.take(np.zeros(0, dtype=np.int64))
        seg = (MAX_SEGMENTS, MAX_SEGMENTS)
        # the open type's length determinant may grow by one octet as the container grows
        budget_first = max_bytes - len(builder.message(empty, seg, True)) - 1
        budget_rest = max_bytes - len(builder.message(empty, seg, False)) - 1
        largest = (int(bits.max()) + 7) // 8 + 1 if n else 0
        if budget_first < largest:
            raise CpmEncodeError(
                f"max_bytes={max_bytes} is too small: the containers and one object need "
                f"{max_bytes - budget_first + largest}"
            )
    kept = np.arange(n)
    counts = _pack(bits, budget_first, budget_rest, max_objects)
    if len(counts) > MAX_SEGMENTS:  # leave out the lowest-scoring boxes
        order = np.argsort(-np.nan_to_num(objs.scores, nan=-1.0), kind="stable")
        k = min(n, MAX_SEGMENTS * max_objects)
        while True:
            kept = np.sort(order[:k])
            counts = _pack(bits[kept], budget_first, budget_rest, max_objects)
            if len(counts) <= MAX_SEGMENTS:
                break
            k -= max(1, k // 64)
    total = len(counts)
    segments = []
    start = 0
    for number, count in enumerate(counts, start=1):
        chunk = codes.take(kept[start : start + count])
        start += count
        segment = (total, number) if total > 1 else None
        segments.append(builder.message(chunk, segment, number == 1))
    if max_bytes is not None and any(len(s) > max_bytes for s in segments):
        # cannot happen with the bounds above; never hand out an oversize segment
        raise AssertionError(
            f"a segment exceeds max_bytes={max_bytes}: {[len(s) for s in segments]}"
        )
    return segments
