"""A run as a Rerun recording: ``bevsplit report RUN --rerun FILE.rrd`` writes one,
``bevsplit demo --viewer rerun`` streams the frames live to a spawned viewer, ``--viewer
rerun-web`` to the web viewer.

The content is the MCAP file's (:mod:`common.reports.mcap_export`), from the same reader
(:class:`common.reports.run_content.RunReader`), on the timeline ``capture_time`` (each frame's
capture time) and the sequence ``frame``:

==================================  =========================================================
entity                              what
==================================  =========================================================
``world/ego``                       Transform3D: the ego in the world (LIDAR_TOP key frame)
``world/ego/LIDAR_TOP``             Transform3D: LIDAR_TOP in the ego
``world/ego/CAM_*``                 Transform3D: the camera in the ego
``world/ego/CAM_*/image``           Pinhole (its intrinsic, RDF axes) and EncodedImage (the JPEG)
``world/ego/cpm``                   Boxes3D: the CPM's objects (red), with their classes
``world/ego/ground_truth``          Boxes3D: the ground truth (green)
``world/ego/perception_range``      LineStrips3D: the CPM's perception range (static)
``adaptation/*``                    Scalars: e2e_ms, lat_max_ms, bw_estimate_mbps, bw_true_mbps,
                                    split, violation (1: violated or lost)
``adaptation/config``               TextLog: the configuration chosen
``accuracy/nds_window``             Scalars: in-time NDS over the last frames (with ground truth)
``telemetry``                       AnyValues: the frame's telemetry line
``cpm``                             AnyValues: the reply's CPM segments (UPER, base64), the
                                    ASN.1 module named
==================================  =========================================================

The blueprint lays out the bird's-eye view (the 3D view of ``world/ego`` from above), the six cameras (with the
boxes projected into them) and the time series.
"""

from __future__ import annotations

import base64
import math
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.perception.detections import CLASS_NAMES, Detections
from common.reports.run_content import (
    CAMERA_CHANNELS,
    CPM_ENCODING,
    CPM_MODULE,
    PERCEPTION_RANGE_M,
    FrameContent,
    Pose,
    RunReader,
)

APP_ID = "bevsplit"
TIMELINE = "capture_time"
CPM_RGB = (255, 65, 54)
GT_RGB = (46, 204, 64)
RANGE_RGB = (150, 150, 150)
#: Height of the bird's-eye view's eye above the ego, m (the perception range fills the view).
BEV_HEIGHT_M = 2.6 * PERCEPTION_RANGE_M
#: The scalar series of ``adaptation/``: (entity, telemetry key).
SERIES = (
    ("e2e_ms", "e2e_ms"),
    ("lat_max_ms", "lat_max_ms"),
    ("bw_estimate_mbps", "bw_estimate_mbps"),
    ("bw_true_mbps", "bw_true_mbps"),
    ("split", "split"),
)


@dataclass
class RerunStats:
    path: Path | None
    frames: int = 0
    images_note: str | None = None


def blueprint() -> rrb.Blueprint:
    """Bird's-eye view and time series on the left, the six cameras on the right."""
    cams = [
        rrb.Spatial2DView(
            origin=f"world/ego/{c}/image", name=c,
            contents=["$origin/**", "/world/ego/cpm", "/world/ego/ground_truth"],
        )
        for c in CAMERA_CHANNELS
    ]  # fmt: skip
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    origin="world/ego",
                    name="bird's-eye view",
                    # from above the ego, forward up the screen: the pictures' bird's-eye view
                    eye_controls=rrb.EyeControls3D(
                        position=(0.0, 0.0, BEV_HEIGHT_M),
                        look_target=(0.0, 0.0, 0.0),
                        eye_up=(1.0, 0.0, 0.0),
                    ),
                ),
                rrb.TimeSeriesView(origin="adaptation", name="adaptation"),
                rrb.TextLogView(origin="adaptation/config", name="configuration"),
                row_shares=[3, 2, 1],
            ),
            rrb.Grid(*cams, grid_columns=3),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=False,
    )


def _transform(pose: Pose) -> rr.Transform3D:
    w, x, y, z = pose.rotation
    return rr.Transform3D(translation=pose.translation, quaternion=rr.Quaternion(xyzw=[x, y, z, w]))


def _boxes(d: Detections, rgb) -> rr.Boxes3D:
    half = np.stack([d.sizes[:, 1], d.sizes[:, 0], d.sizes[:, 2]], axis=1) / 2 if len(d) else []
    quats = [rr.Quaternion(xyzw=[0.0, 0.0, math.sin(y / 2), math.cos(y / 2)]) for y in d.yaw]
    return rr.Boxes3D(
        centers=d.centers if len(d) else [], half_sizes=half, quaternions=quats,
        colors=[rgb] * len(d), labels=[CLASS_NAMES[int(k)] for k in d.labels],
        show_labels=False,
    )  # fmt: skip


def log_static(rec: rr.RecordingStream) -> None:
    t = np.linspace(0, 2 * np.pi, 97)
    ring = np.stack([PERCEPTION_RANGE_M * np.cos(t), PERCEPTION_RANGE_M * np.sin(t), 0 * t], 1)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/ego/perception_range", rr.LineStrips3D([ring], colors=[RANGE_RGB]), static=True)


def _any_values(rec_line: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in rec_line.items() if isinstance(v, bool | int | float | str)}


def log_frame(rec: rr.RecordingStream, f: FrameContent, index: int) -> None:
    """One frame on the recording's timelines."""
    rec.set_time(TIMELINE, timestamp=f.capture_time)
    rec.set_time("frame", sequence=index)
    if f.ego_in_world is not None and f.lidar_in_ego is not None:
        rec.log("world/ego", _transform(f.ego_in_world))
        rec.log("world/ego/LIDAR_TOP", _transform(f.lidar_in_ego))
    for c in f.cameras:
        base = f"world/ego/{c.channel}"
        rec.log(base, _transform(c.in_ego))
        k = np.asarray(c.intrinsic, dtype=np.float64).reshape(3, 3)
        rec.log(f"{base}/image", rr.Pinhole(image_from_camera=k, resolution=[c.width, c.height],
                                           camera_xyz=rr.ViewCoordinates.RDF))  # fmt: skip
        rec.log(f"{base}/image", rr.EncodedImage(contents=c.jpeg, media_type="image/jpeg"))
    if f.boxes is not None:
        rec.log("world/ego/cpm", _boxes(f.boxes.detections, CPM_RGB))
        rec.log("world/ego/ground_truth", _boxes(f.boxes.ground_truth, GT_RGB))
    t = f.telemetry
    for name, key in SERIES:
        v = t.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            rec.log(f"adaptation/{name}", rr.Scalars(float(v)))
    rec.log("adaptation/violation", rr.Scalars(float(bool(t.get("violation") or t.get("lost")))))
    rec.log("adaptation/config", rr.TextLog(str(t.get("config"))))
    if isinstance(t.get("nds_window"), int | float):
        rec.log("accuracy/nds_window", rr.Scalars(float(t["nds_window"])))
    rec.log("telemetry", rr.AnyValues(**_any_values(t)))
    if f.cpm:
        segs = [base64.b64encode(s).decode("ascii") for s in f.cpm]
        rec.log("cpm", rr.AnyValues(uper_base64=segs, asn1_module=CPM_MODULE,
                                    encoding=CPM_ENCODING))  # fmt: skip


def new_recording(name: str) -> rr.RecordingStream:
    """A recording of its own (no global state), with a recording id from the run's name."""
    rid = uuid.uuid5(uuid.NAMESPACE_URL, f"bevsplit:{name}")
    rec = rr.RecordingStream(APP_ID, recording_id=rid, send_properties=False)
    return rec


def export_rerun(reader: RunReader, path: Path) -> RerunStats:
    """Write the run of ``reader`` to ``path`` (a .rrd file, through a temporary file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.part")
    reader.has_images()  # opens the dataroot, or notes why there are no images
    stats = RerunStats(path, images_note=reader.images_note)
    rec = new_recording(str(reader.run_dir.resolve()))
    try:
        rec.save(tmp, default_blueprint=blueprint())
        rec.send_recording_name(reader.run_dir.name)
        log_static(rec)
        for i, f in enumerate(reader.frames()):
            log_frame(rec, f, i)
            stats.frames += 1
        rec.flush()
        rec.disconnect()
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return stats


#: ``bevsplit demo --viewer``: a spawned native viewer, or the web viewer served on 127.0.0.1.
VIEWERS = ("rerun", "rerun-web")


def viewer_executable() -> str | None:
    """The ``rerun`` viewer beside this interpreter (the SDK's wheel installs it there), else
    the one on PATH (None)."""
    path = Path(sys.executable).parent / "rerun"
    return str(path) if path.is_file() else None


class LiveViewer:
    """The frames of a running vehicle, logged to a Rerun viewer as their telemetry lines appear
    (``demo --viewer``): ``rerun`` spawns the native viewer, ``rerun-web`` serves the web viewer
    on ``bind`` (its address is :attr:`url`)."""

    def __init__(self, reader: RunReader, kind: str, *, bind: str = "127.0.0.1",
                 web_port: int | None = None, grpc_port: int | None = None) -> None:  # fmt: skip
        if kind not in VIEWERS:
            raise ValueError(f"--viewer {kind[:40]!r}: expected one of {', '.join(VIEWERS)}")
        self.reader = reader
        self.rec = new_recording(f"{reader.run_dir.resolve()}:live")
        self.url: str | None = None
        self.frames = 0
        if kind == "rerun":
            rr.spawn(executable_path=viewer_executable(), default_blueprint=blueprint(),
                     recording=self.rec)  # fmt: skip
        else:
            grpc = self.rec.serve_grpc(
                bind_ip=bind, grpc_port=grpc_port, default_blueprint=blueprint()
            )
            rr.serve_web_viewer(bind_ip=bind, web_port=web_port, open_browser=False,
                                connect_to=grpc)  # fmt: skip
            self.url = f"http://{bind}:{web_port or 9090}/?url={quote(grpc, safe='')}"
        self.rec.send_recording_name(f"{reader.run_dir.name} (live)")
        log_static(self.rec)

    def poll(self) -> int:
        """Log the frames that appeared since the last call; how many."""
        new = self.reader.poll()
        for f in new:
            log_frame(self.rec, f, self.frames)
            self.frames += 1
        return len(new)

    def close(self) -> str | None:
        """Flush what is logged; a viewer that went away is one line (returned), not an error."""
        try:
            self.rec.flush(timeout_sec=5.0)
        except RuntimeError as exc:
            return f"the Rerun viewer did not take the last frames: {str(exc)[:200]}"
        return None
