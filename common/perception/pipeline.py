"""The perception pipeline's two halves, shared by the profiler and the live nodes.

- :class:`VehiclePipeline` is the paper's Algorithm 2: backbone to the split at a precision, clip,
  quantize, compress, frame (:mod:`common.codec.frame`).
- :class:`CloudPipeline` is Algorithm 3: verify and decode the frame, the rest of BEVFormer, and the
  detections as an ETSI CPM (:mod:`common.perception.cpm`).
- :func:`run_onboard` is the whole model on the vehicle plus the CPM (the fallback when the cloud is
  silent, and the onboard-only configuration).

Each returns its stage timings in milliseconds, named as the profile's components are:
``backbone``, ``clip``, ``quantize``, ``compression`` (compress and pack) on the vehicle;
``decompression`` (verify, decompress, dequantize), ``head`` (blocks after the split, neck, BEV
encoder, decoder) and ``cpm`` on the cloud. The model's stages are timed with the
:class:`~common.perception.device.StageClock` of the model's device (on a GPU each read waits
for the queued kernels first). On a GPU, ``backbone`` includes the features' copy to the host
(the codec works on host memory) and ``head`` the received features' copy to the device.

The CPM's originating station state comes from the frame: its position and heading from the ego pose
(in a local metric map frame, x East, y North, metres, placed on the globe at a configured geodetic
origin), its reference time from the frame's capture time (UNIX seconds on the vehicle's clock).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from common.codec.frame import (
    CodecConfig,
    DecodedFrame,
    EncodedFrame,
    FrameDecoder,
    FrameEncoder,
    FrameHeader,
    FrameLimits,
)
from common.perception.cpm import StationState, encode_cpm
from common.perception.detections import Detections
from common.perception.device import StageClock, stage_clock

#: Default geodetic origin of the map frame: the paper's stationary V2X receiver in Kirchberg,
#: Luxembourg (latitude 49.626478, longitude 6.161993).
DEFAULT_ORIGIN = (49.626478, 6.161993, 0.0)
EARTH_RADIUS_M = 6_378_137.0


def _ms(t0: float, t1: float) -> float:
    return (t1 - t0) * 1e3


def _model_clock(model: Any, clock: StageClock | None) -> StageClock:
    return clock if clock is not None else stage_clock(getattr(model, "device", None))


def features_to_host(feats: Any) -> Any:
    """``SplitFeatures`` with every tensor in host memory (the same object if they are)."""
    if all(t.device.type == "cpu" for t in feats.tensors.values()):
        return feats
    return replace(feats, tensors={n: t.to("cpu") for n, t in feats.tensors.items()})


@dataclass(frozen=True)
class StationConfig:
    """How the cloud describes the originating vehicle in its CPMs."""

    origin_lat_deg: float = DEFAULT_ORIGIN[0]
    origin_lon_deg: float = DEFAULT_ORIGIN[1]
    origin_alt_m: float = DEFAULT_ORIGIN[2]
    station_type: int = 5  # passengerCar


def station_from_meta(
    meta: Any, station_id: int, capture_time: float, config: StationConfig | None = None
):
    """The CPM station state of a frame: geodetic position and heading from its ego pose, the
    reference time from ``capture_time`` (UNIX seconds; ``ValueError`` before 2004, the ITS epoch)."""
    cfg = config or StationConfig()
    east, north, up = (float(v) for v in meta.ego2global_translation[:3])
    w, x, y, z = (float(v) for v in meta.ego2global_rotation[:4])
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))  # CCW from East
    lat0 = math.radians(cfg.origin_lat_deg)
    lat = cfg.origin_lat_deg + math.degrees(north / EARTH_RADIUS_M)
    lon = cfg.origin_lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(lat0)))
    lon = (lon + 180.0) % 360.0 - 180.0
    lat = max(-90.0, min(90.0, lat))
    return StationState(
        station_id=station_id,
        station_type=cfg.station_type,
        latitude_deg=lat,
        longitude_deg=lon,
        altitude_m=cfg.origin_alt_m + up,
        heading_deg=(90.0 - math.degrees(yaw)) % 360.0,
        reference_time=datetime.fromtimestamp(float(capture_time), tz=UTC),
    )


# ------------------------------------------------------------------------------------ vehicle


@dataclass(frozen=True)
class VehicleOutput:
    frame: EncodedFrame
    features: Any  # common.perception.model.SplitFeatures, as the backbone produced them (host)
    timings: dict[str, float]

    @property
    def local_ms(self) -> float:
        return sum(self.timings.values())


class VehiclePipeline:
    """Algorithm 2 on the vehicle: ``process(inputs, split, precision) -> frame bytes``."""

    def __init__(
        self,
        model: Any,
        codec: CodecConfig | None = None,
        *,
        vehicle_id: int,
        hmac_key: bytes | None = None,
        clock: Callable[[], float] = time.time,
        stage_clock: StageClock | None = None,
    ) -> None:
        self.model = model
        self.vehicle_id = vehicle_id
        self.encoder = FrameEncoder(codec, hmac_key=hmac_key)
        self.clock = clock
        self.stage_clock = _model_clock(model, stage_clock)

    def close(self) -> None:
        self.encoder.close()

    def process(
        self, inputs: Any, split: int, precision: str, *, seq: int, capture_time: float
    ) -> VehicleOutput:
        t0 = self.stage_clock.now()
        feats = features_to_host(self.model.run_local(inputs, split=split, precision=precision))
        t1 = self.stage_clock.now()
        frame = self.encoder.encode(
            feats,
            vehicle_id=self.vehicle_id,
            seq=seq,
            capture_time=capture_time,
            send_time=self.clock(),
            meta=inputs.meta.to_wire(),
        )
        et = frame.timings
        timings = {
            "backbone": _ms(t0, t1),
            "clip": et.clip_s * 1e3,
            "quantize": (et.prepare_s + et.quantize_s) * 1e3,
            "compression": (et.compress_s + et.pack_s) * 1e3,
        }
        return VehicleOutput(frame=frame, features=feats, timings=timings)


# -------------------------------------------------------------------------------------- cloud


@dataclass(frozen=True)
class CloudOutput:
    header: FrameHeader
    detections: Detections
    cpm: list[bytes]
    timings: dict[str, float]
    decoded: DecodedFrame | None = field(default=None, repr=False)

    @property
    def cloud_ms(self) -> float:
        return sum(self.timings.values())


class CloudPipeline:
    """Algorithm 3 in the cloud: ``process(frame bytes) -> detections and CPM``.

    Raises :class:`common.codec.FrameDecodeError` for a frame that fails verification and
    ``FrameMetaError``/``ModelInputError`` (both ``ValueError``) for valid frames whose content
    does not fit the model; a node counts and drops all of them.
    """

    def __init__(
        self,
        model: Any,
        decoder: FrameDecoder | None = None,
        *,
        station: StationConfig | None = None,
        cpm_max_bytes: int | None = None,
        stage_clock: StageClock | None = None,
    ) -> None:
        self.model = model
        self.decoder = decoder or FrameDecoder(allowed_shapes(model))
        self.station = station or StationConfig()
        self.cpm_max_bytes = cpm_max_bytes
        self.stage_clock = _model_clock(model, stage_clock)

    def close(self) -> None:
        self.decoder.close()

    def process(
        self, data: bytes, *, history: Any = None, keep_decoded: bool = False
    ) -> CloudOutput:
        from common.perception.model import FrameMeta  # lazy: the model package imports torch

        clock = self.stage_clock
        t0 = clock.now()
        decoded = self.decoder.decode(data)
        header = decoded.header
        meta = FrameMeta.from_wire(header.meta)
        t1 = clock.now()
        dets = self.model.run_cloud(
            split_features(decoded), meta, split=header.split, history=history
        )
        t2 = clock.now()
        cpm = encode_detections(
            dets, meta, header.vehicle_id, header.capture_time, self.station, self.cpm_max_bytes
        )
        t3 = clock.now()
        timings = {"decompression": _ms(t0, t1), "head": _ms(t1, t2), "cpm": _ms(t2, t3)}
        return CloudOutput(header, dets, cpm, timings, decoded if keep_decoded else None)


def split_features(decoded: DecodedFrame):
    """A decoded frame's tensors as the model's ``SplitFeatures`` (float32, every scale 1: the
    codec has dequantized them), ready for ``model.run_cloud``."""
    from common.perception.model.features import SplitFeatures  # lazy: torch

    return SplitFeatures(
        split=decoded.header.split,
        precision=decoded.header.precision,
        tensors=dict(decoded.tensors),
        scales={name: 1.0 for name in decoded.tensors},
    )


def encode_detections(
    dets: Detections,
    meta: Any,
    station_id: int,
    capture_time: float,
    station: StationConfig | None = None,
    max_bytes: int | None = None,
) -> list[bytes]:
    state = station_from_meta(meta, station_id, capture_time, station)
    return encode_cpm(dets, state, max_bytes=max_bytes)


def allowed_shapes(model: Any):
    """FrameLimits that accept exactly the tensors ``model`` expects at every split."""
    shapes: dict[tuple[int, str], tuple[int, ...]] = {}
    cams = model.config.num_cams
    for k in range(1, model.num_blocks + 1):
        for name, shape in model.split_layout(k).items():
            shapes[(k, name)] = (cams, *shape)
    return FrameLimits(allowed_shapes=shapes)


# ------------------------------------------------------------------------------------ onboard


@dataclass(frozen=True)
class OnboardOutput:
    detections: Detections
    cpm: list[bytes]
    timings: dict[str, float]


def run_onboard(
    model: Any,
    inputs: Any,
    *,
    station_id: int,
    capture_time: float,
    history: Any = None,
    station: StationConfig | None = None,
    stage_clock: StageClock | None = None,
) -> OnboardOutput:
    """The whole model on the vehicle, then the CPM (``inference`` and ``cpm`` timings)."""
    clock = _model_clock(model, stage_clock)
    t0 = clock.now()
    dets = model(inputs, history=history)
    t1 = clock.now()
    cpm = encode_detections(dets, inputs.meta, station_id, capture_time, station)
    t2 = clock.now()
    return OnboardOutput(dets, cpm, {"inference": _ms(t0, t1), "cpm": _ms(t1, t2)})
