"""Configuration of the vehicle node: environment variables ``BEVSPLIT_VEHICLE_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_VEHICLE_`` + the field name in capitals
(for docker compose) and a ``bevsplit vehicle run`` flag; flags win.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: The profile used when none is given: the one measured for the nano model on this CPU, when the
#: project ships it, else the paper's table.
DEFAULT_PROFILE = "nano-cpu"
FALLBACK_PROFILE = "paper"


class VehicleSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_VEHICLE_", extra="forbid")

    # Endpoints.
    cloud: str = Field("udp://127.0.0.1:5000", description="where frames go (the link shaper)")
    listen: str | None = Field(
        None, description="local address for replies; udp:// default: an ephemeral port"
    )
    status: str | None = Field(None, description="status REQ/REP endpoint, e.g. tcp://0.0.0.0:7300")
    vehicle_id: int = Field(1, ge=0, lt=1 << 32)
    hmac_key: str | None = Field(None, description="pre-shared key (hex, >= 16 bytes) for HMAC")
    datagram_size: int = Field(1400, ge=64, le=8190)
    send_rate_mbps: float = Field(
        500.0,
        ge=0,
        description="pace each fragment train at this rate (0: no pacing); a burst of a "
        "multi-megabyte frame would overflow the next hop's socket buffer",
    )

    # The loop.
    period_ms: float = Field(1000.0, gt=0, description="camera cycle")
    lat_max_ms: float = Field(1000.0, gt=0, description="latency bound (deadline per frame)")
    mode: Literal["static", "adaptive"] = "adaptive"
    split: int | None = Field(None, ge=1, description="static mode: backbone blocks on board")
    precision: Literal["fp32", "fp16", "fp8"] = "fp16"
    estimator: Literal["oracle", "last", "ewma", "harmonic", "conservative"] = "ewma"
    prior_mbps: float = Field(10.0, ge=0, description="bandwidth assumed before the first sample")
    profile: str | None = Field(
        None,
        description=f"profile name or JSON file; default {DEFAULT_PROFILE} if shipped, else paper",
    )
    correct: bool = Field(True, description="correct the profile online from measurements")
    correction_alpha: float = Field(0.3, gt=0, le=1)
    fallback_after: int = Field(5, ge=1, description="silent cycles before running onboard")
    max_backoff: int = Field(
        64, ge=0, description="adaptive: most periods a configuration is left out after losses"
    )
    frames: int | None = Field(None, gt=0, description="stop after this many frames")
    duration_s: float | None = Field(None, gt=0, description="stop after this long")

    # Model and frames.
    model: str = Field("nano", description="model configuration (test, nano, tiny, small, base)")
    checkpoint: Path | None = None
    threads: int = Field(1, ge=1, description="torch intra-op threads")
    dataroot: Path | None = Field(None, description="nuScenes dataroot (else synthetic scenes)")
    nuscenes_version: str | None = None
    seed: int = 0
    decode_cpm: bool = Field(True, description="decode the CPMs received and count their objects")

    # Output and ground truth.
    out: Path = Field(Path("runs/vehicle"), description="telemetry.jsonl and summary.json go here")
    trace: Path | None = Field(
        None, description="the uplink trace the link replays (true bandwidth)"
    )
    trace_format: Literal["csv", "mahimahi", "gnettrack"] | None = None
    trace_column: str | None = None
    budget: float = Field(1.0, ge=0, description="the link's budget fraction of the trace")
    trace_t0: float | None = Field(
        None, description="UNIX time of the trace's start (the link's start); default: ours"
    )
    trace_loop: bool = True

    @model_validator(mode="after")
    def _check(self) -> VehicleSettings:
        if self.mode == "static" and self.split is None:
            raise ValueError("static mode needs --split")
        if self.estimator == "oracle" and self.trace is None:
            raise ValueError("the oracle estimator needs --trace (the true bandwidth)")
        if self.cloud.startswith("zmq+udp:") and self.listen is None:
            raise ValueError("a zmq+udp:// cloud needs listen (ZeroMQ carries no source address)")
        if self.hmac_key is not None:
            try:
                key = bytes.fromhex(self.hmac_key)
            except ValueError:
                raise ValueError("hmac_key must be hex") from None
            if len(key) < 16:
                raise ValueError("hmac_key must be at least 16 bytes")
        return self
