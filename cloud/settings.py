"""Configuration of the cloud node: environment variables ``BEVSPLIT_CLOUD_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_CLOUD_`` + the field name in capitals (for
docker compose) and a ``bevsplit cloud serve`` flag; flags win.
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class CloudSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_CLOUD_", extra="forbid")

    # Endpoints.
    listen: str = Field("udp://0.0.0.0:6000", description="data plane: where frames arrive")
    reply_to: str | None = Field(
        None,
        description="where replies go; udp:// default: the address each frame came from (the "
        "link shaper's NAT port); required for zmq+udp://",
    )
    pub: str | None = Field(None, description="PUB endpoint for CPMs, e.g. tcp://0.0.0.0:7201")
    status: str | None = Field(None, description="status REQ/REP endpoint, e.g. tcp://0.0.0.0:7200")

    # Model.
    model: str = Field("nano", description="model configuration (test, nano, tiny, small, base)")
    checkpoint: Path | None = None
    threads: int = Field(1, ge=1, description="torch intra-op threads")
    hmac_keys: Path | None = Field(
        None, description='JSON file {"<vehicle id>": "<hex key>"}; then every frame needs HMAC'
    )
    cpm_max_bytes: int | None = Field(None, gt=0, description="segment CPMs above this size")

    # Limits.
    max_vehicles: int = Field(16, gt=0, description="vehicles served at once")
    queue_depth: int = Field(2, gt=0, description="frames waiting per vehicle (oldest dropped)")
    max_wait_ms: float = Field(
        1000.0, gt=0, description="a frame waiting longer than this is stale and dropped"
    )
    max_frame_mb: float = Field(64.0, gt=0, description="largest frame accepted")
    vehicle_buffer_mb: float = Field(
        128.0, gt=0, description="bytes of incomplete frames held per vehicle"
    )
    frame_timeout_s: float = Field(
        0.5, gt=0, description="give up a frame this long after its last fragment"
    )
    vehicle_idle_s: float = Field(60.0, gt=0, description="forget a silent vehicle after this")
    datagram_size: int = Field(1400, ge=64, le=8190, description="reply datagram size")

    # Run.
    duration_s: float | None = Field(None, gt=0, description="stop after this long")
    summary: Path | None = Field(None, description="write the exit summary (JSON) here")

    @model_validator(mode="after")
    def _check(self) -> CloudSettings:
        if self.listen.startswith("zmq+udp:") and self.reply_to is None:
            raise ValueError(
                "a zmq+udp:// listen needs reply_to (ZeroMQ carries no source address)"
            )
        if self.max_frame_mb > self.vehicle_buffer_mb:
            raise ValueError("max_frame_mb must not exceed vehicle_buffer_mb")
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
