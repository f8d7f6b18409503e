"""Configuration of the vehicle node: environment variables ``BEVSPLIT_VEHICLE_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_VEHICLE_`` + the field name in capitals
(for docker compose) and a ``bevsplit vehicle run`` flag ``--field-name``; flags win. The command is
generated from these fields (``common.cli.options``): a field's description is its help.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_serializer, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.compute_settings import ComputeFields
from common.cli.key_settings import KEYS, KeyFields
from common.cli.meta import cli
from common.wire.auth import fingerprint
from vehicle.checks import check_split, model_config

#: The profile used when none is given and the project ships none for the model and engine
#: (:mod:`common.compute.shipped_profiles`): the paper's table.
FALLBACK_PROFILE = "paper"

# Bounds of the settings, where a larger (or smaller) value would break the node; each field's
# description states its own.
MAX_RATE_MBPS = 1_000_000.0  # 1 Tbit/s: no link the vehicle drives is faster
#: 1 kbit/s: slower, a frame takes days to leave; near 0 the pacing interval overflows to inf.
MIN_SEND_RATE_MBPS = 0.001
MIN_PERIOD_MS = 1.0  # no camera cycles faster; a shorter period only spins the loop
MAX_PERIOD_MS = 86_400_000.0  # a day
MAX_LAT_MAX_MS = 3_600_000.0  # an hour (a lost frame is given up one more bound later)
MAX_BACKOFF_PERIODS = 1 << 20  # periods; period * min(max_backoff, 2**n) must stay a float
MAX_BUDGET = 1000.0  # as the link's: a larger factor is not the trace any more

# Help panels of ``bevsplit vehicle run``.
EP = "Endpoints"
#: Where replies come by default over zmq+udp:// (the link's default --vehicle-peer).
ZMQ_DEFAULT_LISTEN = "zmq+udp://0.0.0.0:5001"
LOOP = "Perception loop"
MODEL = "Frames"
OUT = "Output and ground truth"


class VehicleSettings(KeyFields, ComputeFields, BaseSettings):
    # allow_inf_nan=False: every float setting must be finite (inf hangs the loop, nan compares
    # false with every bound).
    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_VEHICLE_", extra="forbid", allow_inf_nan=False
    )

    # Endpoints.
    cloud: str = Field(
        "zmq+udp://127.0.0.1:5000",
        description="Where frames go: the link shaper (or the cloud); zmq+udp:// or udp://.",
        json_schema_extra=cli(EP),
    )
    listen: str | None = Field(
        None,
        description="Local address for replies (zmq+udp://: zmq+udp://0.0.0.0:5001 by default; "
        "udp://: an ephemeral port by default).",
        json_schema_extra=cli(EP),
    )
    status: str | None = Field(
        None,
        description="Status REQ/REP endpoint, e.g. tcp://0.0.0.0:7300.",
        json_schema_extra=cli(EP),
    )
    vehicle_id: int = Field(
        1, ge=0, lt=1 << 32, description="This vehicle's id (uint32).", json_schema_extra=cli(EP)
    )
    hmac_key: str | None = Field(
        None,
        description="Pre-shared key (hex, at least 16 bytes); better in the environment variable "
        "or --hmac-key-file than on the command line (the process list shows it). Summaries "
        "show its fingerprint only.",
        repr=False,
        json_schema_extra=cli(KEYS),
    )
    hmac_key_file: Path | None = Field(
        None,
        description="File holding this vehicle's key in hex (mode 0600), instead of --hmac-key.",
        json_schema_extra=cli(KEYS),
    )
    hmac_keys: Path | None = Field(
        None,
        description="Key file of `bevsplit keys generate` (the cloud's --hmac-keys): this "
        "vehicle's entry is its key (instead of --hmac-key). One of the three is required "
        "unless --insecure.",
        json_schema_extra=cli(KEYS),
    )
    datagram_size: int = Field(
        1400,
        ge=64,
        le=8190,
        description="Datagram size, bytes (64 to 8190).",
        json_schema_extra=cli(EP),
    )
    send_rate_mbps: float = Field(
        500.0,
        ge=0,
        le=MAX_RATE_MBPS,
        description="Pace each fragment train at this rate, Mbit/s (0: no pacing, else at least "
        "0.001, at most 1e6); a burst of a multi-megabyte frame would overflow the next hop's "
        "socket buffer.",
        json_schema_extra=cli(EP),
    )

    # The loop.
    period_ms: float = Field(
        1000.0,
        ge=MIN_PERIOD_MS,
        le=MAX_PERIOD_MS,
        description="Camera cycle, ms (at least 1, at most a day: 86400000).",
        json_schema_extra=cli(LOOP),
    )
    lat_max_ms: float = Field(
        1000.0,
        gt=0,
        le=MAX_LAT_MAX_MS,
        description="Latency bound (the deadline of each frame), ms (at most an hour: 3600000; a "
        "frame with no reply ends lost one more bound after its deadline).",
        json_schema_extra=cli(LOOP),
    )
    mode: Literal["static", "adaptive"] = Field(
        "adaptive",
        description="static (Algorithm 1: --split, --precision) or adaptive (Algorithm 4).",
        json_schema_extra=cli(LOOP),
    )
    split: int | None = Field(
        None,
        ge=1,
        description="Static mode: backbone blocks run on board (1 to the model's blocks: 16 for "
        "test, nano and tiny, 33 for small and base).",
        json_schema_extra=cli(LOOP),
    )
    precision: Literal["fp32", "fp16", "fp8"] = Field(
        "fp16", description="Static mode: precision of the features.", json_schema_extra=cli(LOOP)
    )
    accuracy_tolerance: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Accuracies closer than this count as equal (bevsplit's extension of optPar: among them the lowest-latency configuration within the bound is taken); 0, the default, is the paper's optPar; at most 1.",
        json_schema_extra=cli(LOOP),
    )
    estimator: Literal["oracle", "last", "ewma", "harmonic", "conservative"] = Field(
        "ewma",
        description="Uplink bandwidth estimator (oracle needs --trace).",
        json_schema_extra=cli(LOOP),
    )
    prior_mbps: float = Field(
        10.0,
        ge=0,
        le=MAX_RATE_MBPS,
        description="Bandwidth assumed before the first sample, Mbit/s (at most 1e6).",
        json_schema_extra=cli(LOOP),
    )
    profile: str | None = Field(
        None,
        description="Profile name or JSON file (default: the shipped one measured for --model on "
        f"--engine, e.g. micro-world-cpu-onnx for micro; nano-cpu for other models; else {FALLBACK_PROFILE}).",
        json_schema_extra=cli(LOOP),
    )
    correct: bool = Field(
        True,
        description="Correct the profile online from measurements.",
        json_schema_extra=cli(LOOP),
    )
    correction_alpha: float = Field(
        0.3,
        gt=0,
        le=1,
        description="Weight of a new measurement in the profile correction (above 0, at most 1).",
        json_schema_extra=cli(LOOP),
    )
    fallback_after: int = Field(
        5, ge=1, description="Silent cycles before running onboard.", json_schema_extra=cli(LOOP)
    )
    max_backoff: int = Field(
        64,
        ge=0,
        le=MAX_BACKOFF_PERIODS,
        description="Adaptive: most periods a configuration is left out after lost frames "
        f"(0: never; at most {MAX_BACKOFF_PERIODS}).",
        json_schema_extra=cli(LOOP),
    )
    frames: int | None = Field(
        None, gt=0, description="Stop after this many frames.", json_schema_extra=cli(LOOP)
    )
    duration_s: float | None = Field(
        None,
        gt=0,
        description="Stop after this many seconds (finite).",
        json_schema_extra=cli(LOOP, "--duration"),
    )

    # Frames.
    source: Literal["world", "noise", "nuscenes"] = Field(
        "world",
        description="Camera frames: world (the rendered world: --dataroot, or the default world "
        "rendered once and cached), noise (Gaussian images, for tests) or nuscenes (--dataroot).",
        json_schema_extra=cli(MODEL),
    )
    dataroot: Path | None = Field(
        None,
        description="Dataroot of --source world (a rendered world) or nuscenes.",
        json_schema_extra=cli(MODEL),
    )
    data_split: str | None = Field(
        None,
        description="Scenes of the dataroot to loop over (a devkit or splits.json split; default all).",
        json_schema_extra=cli(MODEL),
    )
    nuscenes_version: str | None = Field(
        None, description="nuScenes version, e.g. v1.0-mini.", json_schema_extra=cli(MODEL)
    )
    seed: int = Field(
        0,
        ge=0,
        description="Seed of the noise frames (>= 0, as numpy's generators need).",
        json_schema_extra=cli(MODEL),
    )
    decode_cpm: bool = Field(
        True,
        description="Decode the CPMs received and count their objects.",
        json_schema_extra=cli(MODEL),
    )

    # Output and ground truth.
    out: Path = Field(
        Path("runs/vehicle"),
        description="Run folder: telemetry.jsonl and summary.json go here.",
        json_schema_extra=cli(OUT),
    )
    record: Literal["mcap", "rerun"] | None = Field(
        None,
        description="Also write the run as OUT/run.mcap (mcap: Foxglove's schemas) or OUT/run.rrd "
        "(rerun) when it ends; meanwhile each reply's CPM bytes go to OUT/cpm.jsonl. Needs the "
        "viz extra.",
        json_schema_extra=cli(OUT),
    )
    trace: Path | None = Field(
        None,
        description="The uplink trace the link replays (records the true bandwidth).",
        json_schema_extra=cli(OUT),
    )
    trace_format: Literal["csv", "mahimahi", "gnettrack"] | None = Field(
        None, description="Format of --trace (default: detected).", json_schema_extra=cli(OUT)
    )
    trace_column: str | None = Field(
        None, description="G-NetTrack rate column of --trace.", json_schema_extra=cli(OUT)
    )
    budget: float = Field(
        1.0,
        ge=0,
        le=MAX_BUDGET,
        description="The link's budget fraction of the trace (at most 1000).",
        json_schema_extra=cli(OUT),
    )
    trace_t0: float | None = Field(
        None,
        ge=0,
        description="UNIX time the link started the trace, s (default: the vehicle's start).",
        json_schema_extra=cli(OUT),
    )
    trace_loop: bool = Field(
        True, description="The link loops the trace.", json_schema_extra=cli(OUT)
    )

    @field_validator("send_rate_mbps")
    @classmethod
    def _paced_or_not(cls, v: float) -> float:
        if 0 < v < MIN_SEND_RATE_MBPS:
            raise ValueError(f"0 (no pacing) or at least {MIN_SEND_RATE_MBPS:g} Mbit/s")
        return v

    @field_validator("model")
    @classmethod
    def _known_model(cls, v: str) -> str:
        model_config(v)
        return v

    @model_validator(mode="after")
    def _check(self) -> VehicleSettings:
        if self.mode == "static" and self.split is None:
            raise ValueError("static mode needs --split")
        if self.split is not None:
            check_split(self.split, model_config(self.model))
        if self.source == "nuscenes" and self.dataroot is None:
            raise ValueError("--source nuscenes needs --dataroot DIR")
        if self.source == "noise" and self.dataroot is not None:
            raise ValueError("--source noise takes no --dataroot (use --source world or nuscenes)")
        if self.estimator == "oracle" and self.trace is None:
            raise ValueError("the oracle estimator needs --trace (the true bandwidth)")
        if self.cloud.startswith("zmq+udp:") and self.listen is None:
            self.listen = ZMQ_DEFAULT_LISTEN  # ZeroMQ carries no source address to reply to
        if self.hmac_key is not None:
            try:
                key = bytes.fromhex(self.hmac_key)
            except ValueError:
                raise ValueError("--hmac-key must be hex") from None
            if len(key) < 16:
                raise ValueError("--hmac-key must be at least 16 bytes")
        given = [self.hmac_key, self.hmac_key_file, self.hmac_keys]
        if sum(x is not None for x in given) > 1:
            raise ValueError("give one of --hmac-key, --hmac-key-file and --hmac-keys")
        self.check_keys(any(x is not None for x in given))
        return self

    @field_serializer("hmac_key")
    def _fingerprint(self, v: str | None) -> str | None:
        """Summaries and status replies show the key's fingerprint, never the key."""
        if v is None:
            return None
        try:
            return f"sha256:{fingerprint(bytes.fromhex(v))}"
        except ValueError:
            return "<not hex>"
