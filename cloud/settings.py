"""Configuration of the cloud node: environment variables ``BEVSPLIT_CLOUD_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_CLOUD_`` + the field name in capitals (for
docker compose) and a ``bevsplit cloud serve`` flag ``--field-name``; flags win. The command is
generated from these fields (``common.cli.options``): a field's description is its help.
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.meta import cli

# Help panels of ``bevsplit cloud serve``.
EP = "Endpoints"
MODEL = "Model"
LIM = "Limits"
RUN = "Run"


class CloudSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_CLOUD_", extra="forbid")

    # Endpoints.
    listen: str = Field(
        "udp://0.0.0.0:6000",
        description="Data plane: where frames arrive.",
        json_schema_extra=cli(EP),
    )
    reply_to: str | None = Field(
        None,
        description="Where replies go (udp://: by default the address each frame came from, the "
        "link shaper's NAT port; zmq+udp://: required).",
        json_schema_extra=cli(EP),
    )
    pub: str | None = Field(
        None,
        description="PUB endpoint for CPMs, topic cpm/<vehicle>/, e.g. tcp://0.0.0.0:7201.",
        json_schema_extra=cli(EP),
    )
    status: str | None = Field(
        None,
        description="Status REQ/REP endpoint, e.g. tcp://0.0.0.0:7200.",
        json_schema_extra=cli(EP),
    )

    # Model.
    model: str = Field(
        "nano",
        description="Model configuration: test, nano, tiny, small, base.",
        json_schema_extra=cli(MODEL),
    )
    checkpoint: Path | None = Field(
        None,
        description="Official BEVFormer checkpoint (else random weights).",
        json_schema_extra=cli(MODEL),
    )
    threads: int = Field(
        1, ge=1, description="Torch intra-op threads.", json_schema_extra=cli(MODEL)
    )
    hmac_keys: Path | None = Field(
        None,
        description='JSON file {"<vehicle id>": "<hex key>"}: then every frame needs its HMAC.',
        json_schema_extra=cli(MODEL),
    )
    cpm_max_bytes: int | None = Field(
        None, gt=0, description="Segment CPMs above this size, bytes.", json_schema_extra=cli(MODEL)
    )

    # Limits.
    max_vehicles: int = Field(
        16, gt=0, description="Vehicles served at once.", json_schema_extra=cli(LIM)
    )
    queue_depth: int = Field(
        2,
        gt=0,
        description="Frames waiting per vehicle; the oldest is dropped.",
        json_schema_extra=cli(LIM),
    )
    max_wait_ms: float = Field(
        1000.0,
        gt=0,
        description="A frame waiting longer than this, ms, is stale and dropped.",
        json_schema_extra=cli(LIM),
    )
    max_frame_mb: float = Field(
        64.0, gt=0, description="Largest frame accepted, MB.", json_schema_extra=cli(LIM)
    )
    vehicle_buffer_mb: float = Field(
        128.0,
        gt=0,
        description="Bytes of incomplete frames held per vehicle, MB.",
        json_schema_extra=cli(LIM),
    )
    frame_timeout_s: float = Field(
        0.5,
        gt=0,
        description="Give a frame up this many seconds after its last fragment.",
        json_schema_extra=cli(LIM, "--frame-timeout"),
    )
    vehicle_idle_s: float = Field(
        60.0,
        gt=0,
        description="Forget a vehicle silent for this many seconds.",
        json_schema_extra=cli(LIM),
    )
    datagram_size: int = Field(
        1400, ge=64, le=8190, description="Reply datagram size, bytes.", json_schema_extra=cli(LIM)
    )

    # Run.
    duration_s: float | None = Field(
        None,
        gt=0,
        description="Stop after this many seconds.",
        json_schema_extra=cli(RUN, "--duration"),
    )
    summary: Path | None = Field(
        None,
        description="Also write the exit summary (JSON) to this file.",
        json_schema_extra=cli(RUN),
    )

    @model_validator(mode="after")
    def _check(self) -> CloudSettings:
        if self.listen.startswith("zmq+udp:") and self.reply_to is None:
            raise ValueError(
                "a zmq+udp:// --listen needs --reply-to (ZeroMQ carries no source address)"
            )
        if self.max_frame_mb > self.vehicle_buffer_mb:
            raise ValueError("--max-frame-mb must not exceed --vehicle-buffer-mb")
        return self

    def load_hmac_keys(self) -> dict[int, bytes] | None:
        """The pre-shared keys, or None; ``ValueError`` naming the file and entry when malformed."""
        if self.hmac_keys is None:
            return None
        try:
            data = json.loads(self.hmac_keys.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{self.hmac_keys}: cannot read HMAC keys: {exc}") from None
        if not isinstance(data, dict) or not data:
            raise ValueError(f"{self.hmac_keys}: expected a JSON object of vehicle id -> hex key")
        keys = {}
        for k, v in data.items():
            try:
                vid, key = int(k), bytes.fromhex(v)
            except (TypeError, ValueError):
                raise ValueError(
                    f"{self.hmac_keys}: entry {k!r}: need an integer id and hex key"
                ) from None
            if not 0 <= vid < 1 << 32 or len(key) < 16:
                raise ValueError(
                    f"{self.hmac_keys}: entry {k!r}: id must be uint32, key >= 16 bytes"
                )
            keys[vid] = key
        return keys
