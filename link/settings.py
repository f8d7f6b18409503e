"""Configuration of the link shaper: environment variables ``BEVSPLIT_LINK_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_LINK_`` + the field name in capitals (for
docker compose), and a ``bevsplit link run`` flag (``--up-mbps`` and so on); flags win.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.wire.link_model import LinkConfig, RateSchedule

#: The rate of an "unshaped" direction (neither a trace nor a fixed rate given), in Mbit/s.
UNSHAPED_MBPS = 10_000.0


class LinkSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_LINK_", extra="forbid")

    # Endpoints (URL scheme picks the transport: udp:// or zmq+udp://).
    vehicle_listen: str = Field("udp://0.0.0.0:5000", description="where vehicles send uplink")
    vehicle_peer: str | None = Field(
        None,
        description="downlink destination; udp:// default: the address each vehicle sent from "
        "(needed for zmq+udp://)",
    )
    cloud: str = Field("udp://127.0.0.1:6000", description="the cloud node's uplink address")
    cloud_listen: str | None = Field(
        None,
        description="local address the cloud replies to; udp:// default: one ephemeral port per "
        "vehicle (needed for zmq+udp://)",
    )
    status: str | None = Field(None, description="status REQ/REP endpoint, e.g. tcp://0.0.0.0:7100")

    # Uplink (vehicle -> cloud).
    up_trace: Path | None = None
    up_format: Literal["csv", "mahimahi", "gnettrack"] | None = None
    up_column: str | None = None
    up_budget: float = Field(1.0, ge=0.0, description="fraction of the trace's rate")
    up_mbps: float | None = Field(None, ge=0.0, description="fixed rate instead of a trace")
    up_delay_ms: float = Field(0.0, ge=0.0)
    up_jitter_ms: float = Field(0.0, ge=0.0)
    up_loss: float = Field(0.0, ge=0.0, le=1.0)
    up_queue_bytes: int = Field(1_000_000, gt=0)

    # Downlink (cloud -> vehicle).
    down_trace: Path | None = None
    down_format: Literal["csv", "mahimahi", "gnettrack"] | None = None
    down_column: str | None = None
    down_budget: float = Field(1.0, ge=0.0)
    down_mbps: float | None = Field(None, ge=0.0)
    down_delay_ms: float = Field(0.0, ge=0.0)
    down_jitter_ms: float = Field(0.0, ge=0.0)
    down_loss: float = Field(0.0, ge=0.0, le=1.0)
    down_queue_bytes: int = Field(1_000_000, gt=0)

    loop: bool = Field(True, description="loop the traces (else the last sample holds)")
    seed: int = 0
    duration_s: float | None = Field(None, gt=0.0, description="stop after this long")
    report_interval_s: float = Field(5.0, gt=0.0)
    summary: Path | None = Field(None, description="write the exit summary (JSON) here")
    max_peers: int = Field(64, gt=0, description="vehicles tracked at once (udp:// NAT table)")
    peer_idle_s: float = Field(120.0, gt=0.0, description="forget a silent vehicle after this")
    max_in_flight_bytes: int = Field(64 << 20, gt=0, description="bytes held per direction")

    @model_validator(mode="after")
    def _one_rate_source(self) -> LinkSettings:
        for d in ("up", "down"):
            if getattr(self, f"{d}_trace") is not None and getattr(self, f"{d}_mbps") is not None:
                raise ValueError(f"give {d}_trace or {d}_mbps, not both")
        # ZeroMQ RADIO/DISH carries no source address, so replies need a configured address.
        if self.vehicle_listen.startswith("zmq+udp:") and self.vehicle_peer is None:
            raise ValueError("a zmq+udp:// vehicle_listen needs vehicle_peer (downlink address)")
        if self.cloud.startswith("zmq+udp:") and self.cloud_listen is None:
            raise ValueError("a zmq+udp:// cloud needs cloud_listen (where the cloud replies)")
        return self

    def schedule(self, direction: Literal["up", "down"]) -> tuple[RateSchedule, str]:
        """The direction's rate schedule and a one-line description of where it came from."""
        trace_path = getattr(self, f"{direction}_trace")
        mbps = getattr(self, f"{direction}_mbps")
        if trace_path is not None:
            from common.adaptation.traces import load_trace

            trace = load_trace(
                trace_path,
                format=getattr(self, f"{direction}_format"),
                column=getattr(self, f"{direction}_column"),
            )
            budget = getattr(self, f"{direction}_budget")
            sched = RateSchedule.from_trace(trace, budget=budget, loop=self.loop)
            desc = f"trace {trace_path} x {budget:g}" + (" (looping)" if self.loop else "")
            return sched, desc
        if mbps is not None:
            return RateSchedule.fixed(mbps), f"fixed {mbps:g} Mbit/s"
        return RateSchedule.fixed(UNSHAPED_MBPS), f"unshaped ({UNSHAPED_MBPS:g} Mbit/s)"

    def link_config(self, direction: Literal["up", "down"]) -> tuple[LinkConfig, str]:
        sched, desc = self.schedule(direction)
        cfg = LinkConfig(
            schedule=sched,
            delay_s=getattr(self, f"{direction}_delay_ms") / 1e3,
            jitter_s=getattr(self, f"{direction}_jitter_ms") / 1e3,
            loss=getattr(self, f"{direction}_loss"),
            queue_limit_bytes=getattr(self, f"{direction}_queue_bytes"),
            seed=self.seed * 2 + (0 if direction == "up" else 1),
        )
        return cfg, desc
