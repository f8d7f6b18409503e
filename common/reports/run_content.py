"""A run folder as frames for other tools: the one reader the exporters (MCAP for Foxglove, Rerun)
share.

A frame is one line of ``telemetry.jsonl`` (the adaptation: configuration, bandwidth, latency,
violation), joined by its ``seq`` with what else the run kept of it:

- ``accuracy.jsonl`` (frames with ground truth): the CPM's objects and the ground truth, both in
  the ego frame of the sample's LIDAR_TOP key frame (x forward, y left, z up), and the sample's
  token;
- the run's dataroot (``summary.json``'s ``camera_frames.dataroot``, read through
  :class:`common.datasets.nuscenes.NuScenesSource`'s tables): the six camera JPEGs as they are on
  disk, each camera's intrinsic at that image size and its pose in the ego frame, the LIDAR_TOP
  pose in the ego frame, and the ego's pose in the world at the LIDAR_TOP key frame;
- ``cpm.jsonl`` (written by the vehicle with ``--record``): the CPM's UPER bytes of each reply,
  one base64 string per segment.

Every frame is stamped with its capture time, so the tools' timelines line up. A run without
ground truth (noise frames, a simulation) has only the telemetry; :attr:`RunReader.images_note`
says why there are no images. :class:`RunReader` also follows a run that is still being written
(``poll``), which is how ``bevsplit demo --viewer`` streams one.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.datasets.accuracy import FrameBoxes, line_frame
from common.datasets.nuscenes import CAMERAS, LIDAR, NuScenesSource, NuScenesSourceError
from common.perception.cpm.sensors import NUSCENES_CAMERAS
from common.reports.progress import TelemetryTail
from common.reports.run_report import RunReportError, load_telemetry

#: The files of a run folder the reader joins.
TELEMETRY, ACCURACY, CPM_LOG, SUMMARY = (
    "telemetry.jsonl",
    "accuracy.jsonl",
    "cpm.jsonl",
    "summary.json",
)
#: The most CPM bytes (``cpm.jsonl``) a vehicle keeps for its recording; later replies are not kept.
MAX_CPM_LOG_BYTES = 64 << 20
#: The ASN.1 module whose PDU the CPM bytes are (UPER), and the PDU's type.
CPM_MODULE = "CPM-PDU-Descriptions"
CPM_PDU = "CollectivePerceptionMessage"
CPM_ENCODING = "asn1-uper"
#: The cameras in BEVFormer's order (that of the dataroot's reader).
CAMERA_CHANNELS = CAMERAS
#: The CPM's perception range (the sensors' largest range), m: drawn around the ego.
PERCEPTION_RANGE_M = max(s.range_m for s in NUSCENES_CAMERAS)


@dataclass(frozen=True)
class Pose:
    """A rigid transform: ``translation`` (m) and ``rotation`` (w, x, y, z) of the child frame in
    the parent frame."""

    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


@dataclass(frozen=True)
class CameraImage:
    channel: str
    jpeg: bytes
    width: int
    height: int
    intrinsic: tuple[float, ...]  # 3x3 row-major, at (width, height)
    in_ego: Pose  # camera axes: x right, y down, z forward


@dataclass(frozen=True)
class FrameContent:
    """One frame: its telemetry line and what the run kept of it (empty where it kept nothing)."""

    seq: int
    capture_time: float  # UNIX s
    telemetry: dict[str, Any]
    boxes: FrameBoxes | None = None  # CPM objects and ground truth, ego frame
    delivered: bool | None = None
    in_time: bool | None = None
    ego_in_world: Pose | None = None
    lidar_in_ego: Pose | None = None
    cameras: tuple[CameraImage, ...] = ()
    cpm: tuple[bytes, ...] = ()

    @property
    def capture_ns(self) -> int:
        return round(self.capture_time * 1e9)


def _pose(record: dict[str, Any]) -> Pose:
    t = tuple(float(x) for x in record["translation"])
    q = tuple(float(x) for x in record["rotation"])
    return Pose((t[0], t[1], t[2]), (q[0], q[1], q[2], q[3]))


def cpm_line(seq: int, segments: tuple[bytes, ...] | list[bytes]) -> dict[str, Any]:
    """One line of ``cpm.jsonl``: a reply's CPM segments (UPER, base64)."""
    return {"seq": seq, "cpm": [base64.b64encode(s).decode("ascii") for s in segments]}


class RunReader:
    """The frames of a run folder (:class:`FrameContent`), finished or still growing.

    ``dataroot`` and ``lat_max_ms`` override the run's ``summary.json`` (which a running vehicle
    writes only at its end)."""

    def __init__(
        self, run_dir: Path, *, dataroot: Path | None = None, lat_max_ms: float | None = None
    ) -> None:
        self.run_dir = Path(run_dir)
        path = self.run_dir / SUMMARY
        self.summary: dict[str, Any] = json.loads(path.read_text()) if path.is_file() else {}
        settings = self.summary.get("settings") or {}
        self.lat_max_ms = lat_max_ms if lat_max_ms is not None else self.summary.get("lat_max_ms")
        if self.lat_max_ms is None:
            self.lat_max_ms = settings.get("lat_max_ms")
        root = dataroot or (self.summary.get("camera_frames") or {}).get("dataroot")
        self.dataroot = Path(root) if root else None
        self.metric = (self.summary.get("accuracy_vs_ground_truth") or {}).get("metric")
        self._tails = {n: TelemetryTail(self.run_dir / n) for n in (TELEMETRY, ACCURACY, CPM_LOG)}
        self._accuracy: dict[int, dict[str, Any]] = {}
        self._cpm: dict[int, tuple[bytes, ...]] = {}
        self._source: NuScenesSource | None = None
        self.images_note: str | None = None
        self._cameras: dict[str, tuple[CameraImage, ...]] = {}

    # -- the dataroot ------------------------------------------------------------------------------
    def _open_source(self) -> NuScenesSource | None:
        if self._source is not None or self.images_note is not None:
            return self._source
        if not (self.run_dir / ACCURACY).is_file():
            self.images_note = (
                f"{self.run_dir}: no {ACCURACY}: its frames had no ground truth (noise frames, or a "
                "simulation), so the recording has the time series only"
            )
        elif self.dataroot is None or not self.dataroot.is_dir():
            self.images_note = (
                f"{self.run_dir}: the run's dataroot {str(self.dataroot)!r} is not there any more, "
                "so the recording has no images (render it again with `bevsplit world render`)"
            )
        else:
            try:
                self._source = NuScenesSource(self.dataroot, config="nano")
            except (NuScenesSourceError, OSError) as exc:
                self.images_note = f"{self.run_dir}: no images: {exc}"
        return self._source

    def has_images(self) -> bool:
        """Whether the frames come with images (opens the dataroot; else
        :attr:`images_note` says why not)."""
        return self._open_source() is not None

    def _sample(self, token: str) -> tuple[Pose, Pose, tuple[CameraImage, ...]]:
        """The ego in the world and LIDAR_TOP in the ego at the key frame, and the six cameras."""
        src = self._open_source()
        assert src is not None
        nusc = src.nusc
        data = nusc.get("sample", token)["data"]
        lidar = nusc.get("sample_data", data[LIDAR])
        ego = _pose(nusc.get("ego_pose", lidar["ego_pose_token"]))
        lidar_in_ego = _pose(nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]))
        if token not in self._cameras:  # the images of a sample looped over are read once each
            cams = []
            for channel in CAMERA_CHANNELS:
                sd = nusc.get("sample_data", data[channel])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                k = tuple(float(v) for row in cs["camera_intrinsic"] for v in row)
                jpeg = (src.dataroot / sd["filename"]).read_bytes()
                cams.append(
                    CameraImage(channel, jpeg, int(sd["width"]), int(sd["height"]), k, _pose(cs))
                )
            self._cameras = {token: tuple(cams)}  # the last sample only: memory stays bounded
        return ego, lidar_in_ego, self._cameras[token]

    # -- frames ------------------------------------------------------------------------------------
    def _read_side_files(self) -> None:
        for line in self._tails[ACCURACY].read_new():
            if "seq" in line:
                self._accuracy[int(line["seq"])] = line
        for line in self._tails[CPM_LOG].read_new():
            if "seq" in line:
                self._cpm[int(line["seq"])] = tuple(base64.b64decode(s) for s in line["cpm"])

    def frame(self, rec: dict[str, Any]) -> FrameContent:
        """The content of the frame of telemetry line ``rec`` (its side lines consumed)."""
        self._read_side_files()
        seq = int(rec["seq"])
        acc = self._accuracy.pop(seq, None)
        cpm = self._cpm.pop(seq, ())
        out = FrameContent(seq=seq, capture_time=float(rec["capture_time"]), telemetry=rec, cpm=cpm)
        if acc is None:
            return out
        try:
            boxes = line_frame(acc)
        except (KeyError, ValueError, TypeError) as exc:
            raise RunReportError(f"{self.run_dir / ACCURACY}: frame seq {seq}: {exc}") from None
        ego = lidar = None
        cams: tuple[CameraImage, ...] = ()
        if self._open_source() is not None:
            try:
                ego, lidar, cams = self._sample(boxes.sample_token)
            except (KeyError, OSError) as exc:
                raise RunReportError(
                    f"{self.run_dir}: sample {boxes.sample_token} of frame seq {seq} is not in "
                    f"the dataroot {self.dataroot}: {exc}"
                ) from None
        return FrameContent(
            seq=seq, capture_time=out.capture_time, telemetry=rec, boxes=boxes,
            delivered=bool(acc.get("delivered")), in_time=bool(acc.get("in_time")),
            ego_in_world=ego, lidar_in_ego=lidar, cameras=cams, cpm=cpm,
        )  # fmt: skip

    def poll(self) -> list[FrameContent]:
        """The frames whose telemetry line appeared since the last call (a growing run)."""
        return [self.frame(rec) for rec in self._tails[TELEMETRY].read_new() if "seq" in rec]

    def frames(self) -> Iterator[FrameContent]:
        """Every frame of a finished run, in order (``RunReportError`` on a malformed folder)."""
        for rec in load_telemetry(self.run_dir):
            yield self.frame(rec)


def telemetry_fields(records: list[dict[str, Any]]) -> list[str]:
    """The telemetry lines' keys, in order of first appearance."""
    seen: dict[str, None] = {}
    for rec in records:
        seen.update(dict.fromkeys(rec))
    return list(seen)
