"""A run as one MCAP file that Foxglove opens (``bevsplit report RUN --mcap``, ``--record mcap``).

Written with the registry's ``mcap`` writer, Foxglove's well-known schemas from
``foxglove-schemas-protobuf`` (protobuf, registered through ``mcap-protobuf-support``) and JSON
Schema for the time series. That pair is pure Python, has no global logging context and writes
the same bytes for the same run folder (no wall clock enters the file); its readers are the same
packages, which is what the tests read the file back with. ``foxglove-sdk`` would do too, but its
MCAP sink is a process-wide logging context built for live logging.

Channels (every message is stamped with its frame's capture time, log and publish time alike):

======================================  ===========================  ======================================
topic                                   schema                       what
======================================  ===========================  ======================================
``/CAM_*/image_compressed``             foxglove.CompressedImage     each camera's JPEG as the dataroot has it
``/CAM_*/camera_info``                  foxglove.CameraCalibration   its intrinsic at that size (frame ``CAM_*``)
``/tf``                                 foxglove.FrameTransforms     ``world -> ego`` (the LIDAR_TOP key
                                                                     frame's ego pose), ``ego -> LIDAR_TOP``
                                                                     and ``ego -> CAM_*``
``/markers/cpm``                        foxglove.SceneUpdate         the CPM's objects, red boxes (ego frame)
``/markers/ground_truth``               foxglove.SceneUpdate         the ground truth, green boxes
``/markers/perception_range``           foxglove.SceneUpdate         the CPM's perception range, a circle
``/telemetry``                          JSON (bevsplit.Telemetry)    the frame's ``telemetry.jsonl`` line as it
                                                                     is: configuration, estimated and true
                                                                     uplink, e2e against lat_max, violation
``/accuracy``                           JSON (bevsplit.Accuracy)     delivered, in time, CPM objects and
                                                                     ground truth, the in-time NDS window
``/cpm``                                CPM-PDU-Descriptions.        each reply's CPM segments, UPER bytes
                                        CollectivePerceptionMessage  (schema encoding ``asn1``: the module's
                                                                     text; message encoding ``asn1-uper``)
======================================  ===========================  ======================================

A run without images (no ground truth, or its dataroot gone) has the time series and the CPM
channel only; a metadata record ``bevsplit.run`` says which run it is and why images are missing.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose as PbPose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from asn1 import module_paths
from common.perception.detections import Detections
from common.reports.run_content import (
    CPM_ENCODING,
    CPM_MODULE,
    CPM_PDU,
    PERCEPTION_RANGE_M,
    FrameContent,
    Pose,
    RunReader,
)
from common.reports.run_report import load_telemetry

WORLD, EGO = "world", "ego"
#: RGBA of the boxes: the CPM's objects red, the ground truth green (as the PNG pictures).
CPM_RGBA = (1.0, 0.255, 0.212, 0.45)
GT_RGBA = (0.18, 0.8, 0.25, 0.3)
RANGE_RGBA = (0.6, 0.6, 0.6, 0.9)
RANGE_POINTS = 96
#: The file the vehicle's and the simulator's ``--record mcap`` write into the run folder.
MCAP_NAME = "run.mcap"
CPM_MODULE_FILE = "cpm_pdu_descriptions.asn"

TELEMETRY_SCHEMA = "bevsplit.Telemetry"
ACCURACY_SCHEMA = "bevsplit.Accuracy"
ACCURACY_FIELDS = {
    "seq": "integer",
    "delivered": "boolean",
    "in_time": "boolean",
    "cpm_objects": "integer",
    "ground_truth_objects": "integer",
    "nds_window": "number",  # absent before the window fills
}


@dataclass
class McapStats:
    """What a file holds: its path, the frames, the messages per topic, and a note on images."""

    path: Path
    frames: int = 0
    messages: Counter = field(default_factory=Counter)
    images_note: str | None = None


def _stamp(ns: int) -> Timestamp:
    t = Timestamp()
    t.FromNanoseconds(ns)
    return t


def _quaternion(wxyz) -> Quaternion:
    w, x, y, z = (float(v) for v in wxyz)
    return Quaternion(x=x, y=y, z=z, w=w)


def _transform(ns: int, parent: str, child: str, pose: Pose) -> FrameTransform:
    tx, ty, tz = pose.translation
    return FrameTransform(
        timestamp=_stamp(ns), parent_frame_id=parent, child_frame_id=child,
        translation=Vector3(x=tx, y=ty, z=tz), rotation=_quaternion(pose.rotation),
    )  # fmt: skip


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int | float):
        return "number"
    if isinstance(v, str):
        return "string"
    return "array" if isinstance(v, list) else "object"


def telemetry_schema(records: list[dict[str, Any]]) -> dict[str, Any]:
    """A JSON Schema of the telemetry lines: each key with the one JSON type its values take.

    One type name per key, as Foxglove's JSON Schema reader takes (it refuses a channel whose
    schema has a list of types or ``"null"``, and draws nothing of it): a value that is null in the
    line (unknown: ``bw_true_mbps`` without a trace, ``e2e_ms`` of a lost frame) is left out of
    the message (:func:`json_message`), so no key needs ``"null"``; a key that is always null is in
    no message and not in the schema. A key whose values are of several types (none is, today)
    gets no type constraint."""
    props: dict[str, set[str]] = {}
    for rec in records:
        for k, v in rec.items():
            if v is not None:
                props.setdefault(k, set()).add(_json_type(v))
    return {
        "title": TELEMETRY_SCHEMA,
        "description": "One frame of the vehicle's telemetry.jsonl (bevsplit); a key that is null "
        "in the line is absent",
        "type": "object",
        "properties": {k: {"type": next(iter(t))} if len(t) == 1 else {} for k, t in props.items()},
        "required": ["seq", "capture_time", "config"],
    }


def json_message(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` without its null values (unknown is an absent key: see :func:`telemetry_schema`)."""
    return {k: v for k, v in doc.items() if v is not None}


def boxes_entity(ns: int, entity_id: str, d: Detections, rgba) -> SceneEntity:
    """``d``'s boxes as cubes in the ego frame (size x = length, y = width, z = height)."""
    colour = Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    cubes = []
    for i in range(len(d)):
        x, y, z = (float(v) for v in d.centers[i])
        w, ln, h = (float(v) for v in d.sizes[i])
        yaw = float(d.yaw[i])
        pose = PbPose(
            position=Vector3(x=x, y=y, z=z),
            orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        cubes.append(CubePrimitive(pose=pose, size=Vector3(x=ln, y=w, z=h), color=colour))
    return SceneEntity(timestamp=_stamp(ns), frame_id=EGO, id=entity_id, frame_locked=True,
                       cubes=cubes)  # fmt: skip


def range_entity(ns: int, radius_m: float) -> SceneEntity:
    pts = [
        Point3(
            x=radius_m * math.cos(2 * math.pi * k / RANGE_POINTS),
            y=radius_m * math.sin(2 * math.pi * k / RANGE_POINTS),
            z=0.0,
        )
        for k in range(RANGE_POINTS)
    ]
    r, g, b, a = RANGE_RGBA
    line = LinePrimitive(
        type=LinePrimitive.LINE_LOOP, thickness=2.0, scale_invariant=True, points=pts,
        color=Color(r=r, g=g, b=b, a=a), pose=PbPose(orientation=Quaternion(w=1.0)),
    )  # fmt: skip
    return SceneEntity(timestamp=_stamp(ns), frame_id=EGO, id="perception_range",
                       frame_locked=True, lines=[line])  # fmt: skip


def accuracy_message(f: FrameContent) -> dict[str, Any]:
    assert f.boxes is not None
    return {
        "seq": f.seq,
        "delivered": bool(f.delivered),
        "in_time": bool(f.in_time),
        "cpm_objects": len(f.boxes.detections),
        "ground_truth_objects": len(f.boxes.ground_truth),
        "nds_window": f.telemetry.get("nds_window"),
    }


class _McapFile:
    """Channels registered on first use; every message at its frame's capture time."""

    def __init__(self, stream) -> None:
        self.writer = Writer(stream, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="bevsplit")
        self._channels: dict[str, int] = {}
        self.counts: Counter = Counter()

    def proto(self, topic: str, ns: int, message: Any) -> None:
        if topic not in self._channels:
            schema = register_schema(self.writer, type(message))
            self._channels[topic] = self.writer.register_channel(topic, "protobuf", schema)
        self._add(topic, ns, message.SerializeToString())

    def json(self, topic: str, ns: int, message: dict[str, Any], schema: dict[str, Any]) -> None:
        if topic not in self._channels:
            sid = self.writer.register_schema(
                schema["title"], "jsonschema", json.dumps(schema).encode()
            )
            self._channels[topic] = self.writer.register_channel(topic, "json", sid)
        self._add(topic, ns, json.dumps(json_message(message)).encode())

    def raw(self, topic: str, ns: int, data: bytes, schema: tuple[str, str, bytes], meta) -> None:
        if topic not in self._channels:
            sid = self.writer.register_schema(*schema)
            self._channels[topic] = self.writer.register_channel(topic, CPM_ENCODING, sid, meta)
        self._add(topic, ns, data)

    def _add(self, topic: str, ns: int, data: bytes) -> None:
        self.writer.add_message(
            self._channels[topic], log_time=ns, data=data, publish_time=ns,
            sequence=self.counts[topic],
        )  # fmt: skip
        self.counts[topic] += 1


@lru_cache(maxsize=1)
def _cpm_schema() -> tuple[str, str, bytes]:
    path = next(p for p in module_paths() if Path(p).name == CPM_MODULE_FILE)
    return (f"{CPM_MODULE}.{CPM_PDU}", "asn1", Path(path).read_bytes())


def _write_frame(m: _McapFile, f: FrameContent, tele_schema: dict[str, Any]) -> None:
    ns = f.capture_ns
    if f.ego_in_world is not None and f.lidar_in_ego is not None:
        tfs = [_transform(ns, WORLD, EGO, f.ego_in_world),
               _transform(ns, EGO, "LIDAR_TOP", f.lidar_in_ego)]  # fmt: skip
        tfs += [_transform(ns, EGO, c.channel, c.in_ego) for c in f.cameras]
        m.proto("/tf", ns, FrameTransforms(transforms=tfs))
    for c in f.cameras:
        m.proto(f"/{c.channel}/image_compressed", ns,
                CompressedImage(timestamp=_stamp(ns), frame_id=c.channel, data=c.jpeg, format="jpeg"))  # fmt: skip
        k = list(c.intrinsic)
        p = [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]
        m.proto(f"/{c.channel}/camera_info", ns,
                CameraCalibration(timestamp=_stamp(ns), frame_id=c.channel, width=c.width,
                                  height=c.height, distortion_model="", D=[], K=k,
                                  R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=p))  # fmt: skip
    if f.boxes is not None:
        for topic, entity, d, rgba in (
            ("/markers/cpm", "cpm", f.boxes.detections, CPM_RGBA),
            ("/markers/ground_truth", "ground_truth", f.boxes.ground_truth, GT_RGBA),
        ):
            m.proto(topic, ns, SceneUpdate(entities=[boxes_entity(ns, entity, d, rgba)]))
        m.proto("/markers/perception_range", ns,
                SceneUpdate(entities=[range_entity(ns, PERCEPTION_RANGE_M)]))  # fmt: skip
        acc_schema = {"title": ACCURACY_SCHEMA, "type": "object",
                      "properties": {k: {"type": t} for k, t in ACCURACY_FIELDS.items()}}  # fmt: skip
        m.json("/accuracy", ns, accuracy_message(f), acc_schema)
    m.json("/telemetry", ns, f.telemetry, tele_schema)
    meta = {"asn1_module": CPM_MODULE, "pdu": CPM_PDU, "encoding": "UPER (ITU-T X.691)"}
    for seg in f.cpm:
        m.raw("/cpm", ns, seg, _cpm_schema(), meta)


def run_metadata(reader: RunReader, frames: int) -> dict[str, str]:
    s = reader.summary
    acc = s.get("accuracy_vs_ground_truth") or {}
    in_time = (acc.get("in_time") or {}).get("nds")
    out = {
        "run": str(reader.run_dir),
        "frames": str(frames),
        "lat_max_ms": str(reader.lat_max_ms),
        "profile": str(s.get("profile")),
        "engine": str(s.get("engine")),
        "dataroot": str(reader.dataroot) if reader.dataroot else "",
        "accuracy_metric": str(reader.metric or ""),
        "nds_in_time": "" if in_time is None else f"{in_time:.6f}",
        "images": reader.images_note or "the six cameras of every frame with ground truth",
    }
    return out


def export_mcap(reader: RunReader, path: Path) -> McapStats:
    """Write the run of ``reader`` to ``path`` (through a temporary file beside it, so a failure
    leaves no half file); the stats of what was written."""
    path = Path(path)
    records = load_telemetry(reader.run_dir)
    schema = telemetry_schema(records)
    reader.has_images()  # opens the dataroot, or notes why there are no images
    tmp = path.with_name(f".{path.name}.part")
    stats = McapStats(path)
    try:
        with tmp.open("wb") as stream:
            m = _McapFile(stream)
            for f in reader.frames():
                _write_frame(m, f, schema)
                stats.frames += 1
            m.writer.add_metadata("bevsplit.run", run_metadata(reader, stats.frames))
            m.writer.finish()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    stats.messages = m.counts
    stats.images_note = reader.images_note
    return stats
