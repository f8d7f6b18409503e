"""ETSI Collective Perception Messages (TS 103 324 V2.1.1) in UPER, from and to detections.

``encode_cpm(detections, station, ...) -> list[bytes]`` (one CPM, or its segments) and
``decode_cpm(data) -> DecodedCpm`` (raises :class:`CpmDecodeError` on malformed bytes); see
:mod:`common.perception.cpm.encoder` for the frames and the handling of out-of-range values.
"""

from common.perception.cpm.decoder import MAX_CPM_BYTES, DecodedCpm, decode_cpm, merge_segments
from common.perception.cpm.encoder import ego_to_enu, encode_cpm, enu_to_ego
from common.perception.cpm.errors import CpmDecodeError, CpmEncodeError, CpmError
from common.perception.cpm.sensors import NUSCENES_CAMERAS, CameraSensor
from common.perception.cpm.spec import cpm_spec
from common.perception.cpm.station import StationState
from common.perception.cpm.timestamp import timestamp_its, timestamp_its_to_datetime

__all__ = [
    "MAX_CPM_BYTES",
    "NUSCENES_CAMERAS",
    "CameraSensor",
    "CpmDecodeError",
    "CpmEncodeError",
    "CpmError",
    "DecodedCpm",
    "StationState",
    "cpm_spec",
    "decode_cpm",
    "ego_to_enu",
    "encode_cpm",
    "enu_to_ego",
    "merge_segments",
    "timestamp_its",
    "timestamp_its_to_datetime",
]
