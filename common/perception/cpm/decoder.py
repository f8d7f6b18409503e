"""CPM bytes -> station state, raw perceived objects and detections in the sender's ego frame.

The decoder accepts any CPM a standard station may send (polar velocities, missing optional fields,
classes bevsplit never sends) and rejects with :class:`CpmDecodeError` anything that is not a valid
CPM: too long, not UPER of ``CollectivePerceptionMessage``, a wrong header, an unknown or
undecodable container, a value outside the standard's constraints, an unavailable
reference position (the objects could not be placed). Input is bounded by
:data:`MAX_CPM_BYTES`; every list in a CPM is size-constrained, so decoding allocates at most a few
objects per input byte.

Converting back to the ego frame uses the heading of the originating vehicle container (see
:mod:`common.perception.cpm.encoder` for the frames). Without one (a roadside unit, or heading unavailable) the
heading is taken as 0, i.e. ego x = North, y = West, and ``heading_available`` is False. Codes
become physical values: out-of-range codes give the range's bound, unavailable codes (or absent
fields) NaN.
Boxes without a classification are labelled ``car``, with the perception quality as score.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Any

import numpy as np
from pydantic import ValidationError

from common.perception.cpm import values as v
from common.perception.cpm.classes import VEHICLE_SUBCLASS_VALUES, label_of_object_class
from common.perception.cpm.encoder import (
    CONTAINER_ORIGINATING_VEHICLE,
    CONTAINER_PERCEIVED_OBJECTS,
    CONTAINER_SENSOR_INFORMATION,
    MESSAGE_ID_CPM,
    PROTOCOL_VERSION,
    enu_to_ego,
)
from common.perception.cpm.errors import CpmDecodeError
from common.perception.cpm.spec import cpm_spec
from common.perception.cpm.station import StationState
from common.perception.cpm.timestamp import timestamp_its_to_datetime
from common.perception.cpm.uper_objects import Unsupported, decode_container
from common.perception.detections import CLASS_NAMES, Detections
from common.wire.reply import MAX_CPM_BYTES

_CONTAINER_TYPES = {
    CONTAINER_ORIGINATING_VEHICLE: "OriginatingVehicleContainer",
    2: "OriginatingRsuContainer",
    CONTAINER_SENSOR_INFORMATION: "SensorInformationContainer",
    4: "PerceptionRegionContainer",
    CONTAINER_PERCEIVED_OBJECTS: "PerceivedObjectContainer",
}
_CAR = CLASS_NAMES.index("car")


@dataclass(frozen=True)
class DecodedCpm:
    """One decoded CPM (or several merged segments, see :func:`merge_segments`)."""

    station: StationState
    heading_available: bool
    reference_time_its: int
    segment: tuple[int, int] | None  # (totalMsgNo, thisMsgNo) when segmented
    number_of_perceived_objects: int | None  # None when there is no perceived object container
    raw: dict[str, Any]  # the outer message as asn1tools decodes it (containerData as bytes)
    containers: dict[int, Any]  # containerId -> decoded container value
    objects: list[dict[str, Any]]  # the PerceivedObject values as decoded
    object_ids: np.ndarray  # (N,) int64, -1 where absent
    detections: Detections  # the objects in the sender's ego frame
    segments: tuple[int, ...] = field(default=())  # thisMsgNo of merged segments

    @property
    def reference_time(self) -> datetime:
        return self.station.reference_time


def _decode(spec: Any, type_name: str, data: bytes, what: str) -> Any:
    try:
        return spec.decode(type_name, data, check_constraints=True)
    except Exception as exc:  # asn1tools raises several types (DecodeError, IndexError, ...)
        raise CpmDecodeError(f"{what}: not a valid {type_name}: {exc}") from None


def _decode_container(spec: Any, cid: int, type_name: str, data: bytes) -> Any:
    if cid == CONTAINER_PERCEIVED_OBJECTS:
        try:
            return decode_container(data)
        except Unsupported:
            pass  # components the fast decoder does not cover: asn1tools decodes it
    return _decode(spec, type_name, data, f"container {cid}")


def _coordinate(c: dict[str, Any] | None) -> float:
    return math.nan if c is None else c["value"] / 100.0


def _velocity_component(c: dict[str, Any] | None) -> float:
    if c is None or c["value"] == v.VEL_UNAVAILABLE:
        return math.nan
    return c["value"] / 100.0


def _dimension(d: dict[str, Any] | None) -> float:
    if d is None or d["value"] == v.DIM_UNAVAILABLE:
        return math.nan
    return d["value"] / 10.0


def _enu_velocity(vel: Any) -> tuple[float, float]:
    if vel is None:
        return math.nan, math.nan
    kind, value = vel
    if kind == "cartesianVelocity":
        return _velocity_component(value["xVelocity"]), _velocity_component(value["yVelocity"])
    speed = value["velocityMagnitude"]["speedValue"]
    direction = value["velocityDirection"]["value"]
    if speed == 16383 or direction >= 3600:  # SpeedValue / CartesianAngleValue unavailable
        return math.nan, math.nan
    a = math.radians(direction / 10.0)
    return speed / 100.0 * math.cos(a), speed / 100.0 * math.sin(a)


def _check_classes(objects: list[dict[str, Any]]) -> None:
    for i, obj in enumerate(objects):
        for entry in obj.get("classification", ()):
            kind, value = entry["objectClass"]
            if kind == "vehicleSubClass" and value not in VEHICLE_SUBCLASS_VALUES:
                raise CpmDecodeError(
                    f"perceived object {i}: vehicleSubClass {value} is not in the standard's set "
                    "(unknown | passengerCar..tram | agricultural)"
                )


def objects_to_detections(objects: list[dict[str, Any]], heading_deg: float) -> Detections:
    """Decoded PerceivedObject values -> :class:`Detections` in the ego frame of ``heading_deg``."""
    n = len(objects)
    if n == 0:
        return Detections.empty()
    east = np.empty(n)
    north = np.empty(n)
    z = np.empty(n)
    ve = np.empty(n)
    vn = np.empty(n)
    zangle = np.empty(n)
    sizes = np.empty((n, 3))
    scores = np.empty(n)
    labels = np.empty(n, dtype=np.int64)
    for i, obj in enumerate(objects):
        pos = obj["position"]
        east[i] = _coordinate(pos["xCoordinate"])
        north[i] = _coordinate(pos["yCoordinate"])
        z[i] = _coordinate(pos.get("zCoordinate"))
        ve[i], vn[i] = _enu_velocity(obj.get("velocity"))
        angles = obj.get("angles")
        a = v.ANGLE_UNAVAILABLE if angles is None else angles["zAngle"]["value"]
        zangle[i] = math.nan if a >= 3600 else a / 10.0
        length = _dimension(obj.get("objectDimensionX"))
        width = _dimension(obj.get("objectDimensionY"))
        sizes[i] = (width, length, _dimension(obj.get("objectDimensionZ")))
        classes = obj.get("classification")
        score = math.nan
        label = _CAR
        if classes:
            best = max(classes, key=lambda e: e["confidence"] % v.CONFIDENCE_LEVEL_UNAVAILABLE)
            mapped = label_of_object_class(best["objectClass"], length, width)
            label = _CAR if mapped is None else mapped
            if best["confidence"] != v.CONFIDENCE_LEVEL_UNAVAILABLE:
                score = best["confidence"] / 100.0
        if math.isnan(score) and "objectPerceptionQuality" in obj:
            score = obj["objectPerceptionQuality"] / v.QUALITY_MAX
        scores[i] = score
        labels[i] = label
    x, y = enu_to_ego(east, north, heading_deg)
    vx, vy = enu_to_ego(ve, vn, heading_deg)
    yaw = np.radians(zangle - 90.0 + heading_deg)
    yaw = np.mod(yaw + math.pi, 2 * math.pi) - math.pi
    return Detections(
        centers=np.stack([x, y, z], axis=1),
        sizes=sizes,
        yaw=yaw,
        velocity=np.stack([vx, vy], axis=1),
        scores=scores,
        labels=labels,
    )


def _station(raw: dict[str, Any], heading_deg: float, heading_confidence: int) -> StationState:
    mc = raw["payload"]["managementContainer"]
    ref = mc["referencePosition"]
    lat, lon = ref["latitude"], ref["longitude"]
    if lat == v.LATITUDE_UNAVAILABLE or lon == v.LONGITUDE_UNAVAILABLE or lon == -1800000000:
        raise CpmDecodeError("reference position latitude/longitude unavailable")
    ellipse = ref["positionConfidenceEllipse"]
    alt = ref["altitude"]

    def semi(code: int) -> float | None:
        return None if code in (0, v.SEMI_AXIS_UNAVAILABLE) else code / 100.0

    orientation = ellipse["semiMajorOrientation"]
    try:
        return StationState(
            station_id=raw["header"]["stationId"],
            station_type=0,  # not carried by a CPM: unknown
            latitude_deg=lat / 1e7,
            longitude_deg=lon / 1e7,
            altitude_m=None
            if alt["altitudeValue"] == v.ALTITUDE_UNAVAILABLE
            else alt["altitudeValue"] / 100.0,
            altitude_confidence_m=v.altitude_confidence_m(alt["altitudeConfidence"]),
            heading_deg=heading_deg,
            heading_confidence_deg=None
            if heading_confidence >= v.WGS84_CONFIDENCE_OUT_OF_RANGE
            else heading_confidence / 10.0,
            position_semi_major_m=semi(ellipse["semiMajorConfidence"]),
            position_semi_minor_m=semi(ellipse["semiMinorConfidence"]),
            position_semi_major_orientation_deg=None if orientation >= 3600 else orientation / 10.0,
            reference_time=timestamp_its_to_datetime(mc["referenceTime"]),
        )
    except ValidationError as exc:  # not reachable from valid codes; never escapes
        raise CpmDecodeError(f"station state: {exc}") from None


def decode_cpm(data: bytes) -> DecodedCpm:
    """Decode one CPM (UPER). Raises :class:`CpmDecodeError` naming what is wrong."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CpmDecodeError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if not data:
        raise CpmDecodeError("empty input")
    if len(data) > MAX_CPM_BYTES:
        raise CpmDecodeError(f"{len(data)} bytes exceed the limit of {MAX_CPM_BYTES}")
    spec = cpm_spec()
    raw = _decode(spec, "CollectivePerceptionMessage", data, "message")
    header = raw["header"]
    if header["messageId"] != MESSAGE_ID_CPM:
        raise CpmDecodeError(f"messageId {header['messageId']} is not cpm ({MESSAGE_ID_CPM})")
    if header["protocolVersion"] != PROTOCOL_VERSION:
        raise CpmDecodeError(
            f"protocolVersion {header['protocolVersion']} is not {PROTOCOL_VERSION} (CPM V2)"
        )
    containers: dict[int, Any] = {}
    for wrapped in raw["payload"]["cpmContainers"]:
        cid = wrapped["containerId"]
        type_name = _CONTAINER_TYPES.get(cid)
        if type_name is None:
            raise CpmDecodeError(f"unknown containerId {cid}")
        if cid in containers:
            raise CpmDecodeError(f"containerId {cid} appears twice")
        containers[cid] = _decode_container(spec, cid, type_name, wrapped["containerData"])
    if CONTAINER_ORIGINATING_VEHICLE in containers and 2 in containers:
        raise CpmDecodeError("both an originating vehicle and an originating RSU container")
    heading_code, heading_conf = v.ANGLE_UNAVAILABLE, v.WGS84_CONFIDENCE_UNAVAILABLE
    if CONTAINER_ORIGINATING_VEHICLE in containers:
        angle = containers[CONTAINER_ORIGINATING_VEHICLE]["orientationAngle"]
        heading_code, heading_conf = angle["value"], angle["confidence"]
    heading_available = heading_code < 3600
    heading_deg = heading_code / 10.0 if heading_available else 0.0
    poc = containers.get(CONTAINER_PERCEIVED_OBJECTS)
    objects = [] if poc is None else poc["perceivedObjects"]
    _check_classes(objects)
    segmentation = raw["payload"]["managementContainer"].get("segmentationInfo")
    segment = None
    if segmentation is not None:
        segment = (segmentation["totalMsgNo"], segmentation["thisMsgNo"])
        if segment[1] > segment[0]:
            raise CpmDecodeError(f"segment {segment[1]} of {segment[0]}")
    return DecodedCpm(
        station=_station(raw, heading_deg, heading_conf),
        heading_available=heading_available,
        reference_time_its=raw["payload"]["managementContainer"]["referenceTime"],
        segment=segment,
        number_of_perceived_objects=None if poc is None else poc["numberOfPerceivedObjects"],
        raw=raw,
        containers=containers,
        objects=objects,
        object_ids=np.array([o.get("objectId", -1) for o in objects], dtype=np.int64),
        detections=objects_to_detections(objects, heading_deg),
        segments=() if segment is None else (segment[1],),
    )


def merge_segments(parts: Sequence[DecodedCpm]) -> DecodedCpm:
    """Join the segments of one message generation (same station and reference time).

    Raises :class:`CpmDecodeError` when the parts do not belong together or repeat a segment. The
    result has the first segment's containers plus every segment's objects, in segment order.
    """
    if not parts:
        raise CpmDecodeError("no segments to merge")
    first = parts[0]
    key = (first.station.station_id, first.reference_time_its)
    seen: set[int] = set()
    for p in parts:
        if (p.station.station_id, p.reference_time_its) != key:
            raise CpmDecodeError("segments from different stations or reference times")
        if p.segment is None:
            if len(parts) > 1:
                raise CpmDecodeError("an unsegmented CPM cannot be merged with others")
            continue
        if p.segment[0] != (first.segment or (0,))[0]:
            raise CpmDecodeError("segments disagree on totalMsgNo")
        if p.segment[1] in seen:
            raise CpmDecodeError(f"segment {p.segment[1]} repeated")
        seen.add(p.segment[1])
    ordered = sorted(parts, key=lambda p: (p.segment or (1, 1))[1])
    objects = [o for p in ordered for o in p.objects]
    containers = {}
    for p in reversed(ordered):
        containers.update(p.containers)
    heading = first.station.heading_deg
    return replace(
        ordered[0],
        containers=containers,
        objects=objects,
        object_ids=np.concatenate([p.object_ids for p in ordered]),
        detections=objects_to_detections(objects, heading),
        segments=tuple(sorted(seen)),
    )
