"""Configuration of the link shaper: environment variables ``BEVSPLIT_LINK_*`` and CLI flags.

Every field is an environment variable named ``BEVSPLIT_LINK_`` + the field name in capitals (for
docker compose), and a ``bevsplit link run`` flag ``--field-name`` (``--up-mbps`` and so on); flags
win. The command is generated from these fields (``common.cli.options``): a field's description is
its help.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, create_model, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.key_settings import KEYS, KeyFields
from common.cli.meta import cli
from common.wire.link_model import LinkConfig, RateSchedule

#: The rate of an "unshaped" direction (neither a trace nor a fixed rate given), in Mbit/s.
UNSHAPED_MBPS = 10_000.0

# Help panels of ``bevsplit link run``.
EP = "Endpoints"
UP = "Uplink (vehicle -> cloud)"
DOWN = "Downlink (cloud -> vehicle)"
RUN = "Run"

# Bounds of the settings, where a larger value would break the link; each field's description
# states its own.
MAX_RATE_MBPS = 1_000_000.0  # 1 Tbit/s
MAX_BUDGET = 1000.0  # a trace scaled beyond this is not the trace any more
MAX_DELAY_MS = 3_600_000.0  # an hour, one way
MAX_INTERVAL_S = 86_400.0  # a day
MIN_REPORT_INTERVAL_S = 0.1  # each report is a line: a shorter interval floods the log
#: udp:// opens one socket toward the cloud per vehicle: within the ephemeral port range.
MAX_PEERS = 16_384

#: The downlink and the cloud-facing address by default over zmq+udp:// (the vehicle's default
#: --listen and the cloud's default --reply-to).
ZMQ_DEFAULT_VEHICLE_PEER = "zmq+udp://127.0.0.1:5001"
ZMQ_DEFAULT_CLOUD_LISTEN = "zmq+udp://0.0.0.0:6001"


class LinkEndpoints(KeyFields):
    """Where the link listens and sends, and its keys."""

    # Endpoints (URL scheme picks the transport: udp:// or zmq+udp://).
    vehicle_listen: str = Field(
        "zmq+udp://0.0.0.0:5000",
        description="Where vehicles send to (zmq+udp:// or udp://).",
        json_schema_extra=cli(EP),
    )
    vehicle_peer: str | None = Field(
        None,
        description="Downlink destination (zmq+udp://: zmq+udp://127.0.0.1:5001, the vehicle's "
        "--listen, by default; udp://: by default the address each vehicle sent from).",
        json_schema_extra=cli(EP),
    )
    cloud: str = Field(
        "zmq+udp://127.0.0.1:6000",
        description="The cloud node's uplink address.",
        json_schema_extra=cli(EP),
    )
    cloud_listen: str | None = Field(
        None,
        description="Local address the cloud replies to (zmq+udp://: zmq+udp://0.0.0.0:6001, "
        "the cloud's --reply-to, by default; udp://: by default one ephemeral port per vehicle).",
        json_schema_extra=cli(EP),
    )
    status: str | None = Field(
        None,
        description="Status REQ/REP endpoint, e.g. tcp://0.0.0.0:7100.",
        json_schema_extra=cli(EP),
    )
    hmac_keys: Path | None = Field(
        None,
        description="The cloud's key file (`bevsplit keys generate`, mode 0600): the link relays "
        "only datagrams that authenticate (up: as their vehicle, down: as the cloud's to it) and "
        "learns a vehicle's address only from those. Required unless --insecure.",
        json_schema_extra=cli(KEYS),
    )


def direction_fields(d: Literal["up", "down"], name: str, panel: str) -> type[BaseModel]:
    """The fields of one direction, written once for both: ``<d>_trace`` ... ``<d>_queue_bytes``
    (``--up-mbps``, ``BEVSPLIT_LINK_DOWN_DELAY_MS`` and so on)."""
    extra = cli(panel)
    fields: dict[str, Any] = {
        "trace": (Path | None, Field(
            None, description=f"{name} trace file (csv, mahimahi, gnettrack).",
            json_schema_extra=extra,
        )),
        "format": (Literal["csv", "mahimahi", "gnettrack"] | None, Field(
            None, description=f"Format of --{d}-trace (default: detected).", json_schema_extra=extra
        )),
        "column": (str | None, Field(
            None, description=f"G-NetTrack rate column of --{d}-trace.", json_schema_extra=extra
        )),
        "budget": (float, Field(
            1.0, ge=0.0, le=MAX_BUDGET, description="Fraction of the trace's rate (at most 1000).",
            json_schema_extra=extra,
        )),
        "mbps": (float | None, Field(
            None, ge=0.0, le=MAX_RATE_MBPS,
            description="Fixed rate instead of a trace, Mbit/s, at most 1e6 (neither: unshaped).",
            json_schema_extra=extra,
        )),
        "delay_ms": (float, Field(
            0.0, ge=0.0, le=MAX_DELAY_MS,
            description="Base one-way delay, ms (at most an hour: 3600000).",
            json_schema_extra=extra,
        )),
        "jitter_ms": (float, Field(
            0.0, ge=0.0, le=MAX_DELAY_MS,
            description="Extra delay, uniform in [0, jitter], ms (at most an hour: 3600000).",
            json_schema_extra=extra,
        )),
        "loss": (float, Field(
            0.0, ge=0.0, le=1.0, description="Random loss probability (0 to 1).",
            json_schema_extra=extra,
        )),
        "queue_bytes": (int, Field(
            1_000_000, gt=0, description="Drop-tail queue limit, bytes.", json_schema_extra=extra
        )),
    }  # fmt: skip
    return create_model(
        f"{name}Fields", __base__=BaseModel, **{f"{d}_{k}": v for k, v in fields.items()}
    )


UplinkFields = direction_fields("up", "Uplink", UP)
DownlinkFields = direction_fields("down", "Downlink", DOWN)


# The bases in reverse: pydantic takes the fields of the last base first, so the options read
# endpoints, uplink, downlink, then the run's.
class LinkSettings(DownlinkFields, UplinkFields, LinkEndpoints, BaseSettings):  # type: ignore[misc, valid-type]
    # allow_inf_nan=False: every float setting must be finite (an infinite delay holds every
    # datagram for ever, nan compares false with every bound).
    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_LINK_", extra="forbid", allow_inf_nan=False
    )

    # Run.
    loop: bool = Field(
        True,
        description="Loop the traces (else the last sample holds).",
        json_schema_extra=cli(RUN),
    )
    seed: int = Field(
        0,
        ge=0,
        description="Seed of loss and jitter (>= 0, as numpy's generators need).",
        json_schema_extra=cli(RUN),
    )
    duration_s: float | None = Field(
        None,
        gt=0.0,
        description="Stop after this many seconds (finite).",
        json_schema_extra=cli(RUN, "--duration"),
    )
    report_interval_s: float = Field(
        5.0,
        ge=MIN_REPORT_INTERVAL_S,
        le=MAX_INTERVAL_S,
        description="Seconds between reports (at least 0.1, at most a day).",
        json_schema_extra=cli(RUN, "--report-interval"),
    )
    summary: Path | None = Field(
        None,
        description="Also write the exit summary (JSON) to this file.",
        json_schema_extra=cli(RUN),
    )
    max_peers: int = Field(
        64,
        gt=0,
        le=MAX_PEERS,
        description=f"Vehicles tracked at once (the udp:// NAT table; at most {MAX_PEERS}, one "
        "socket toward the cloud each).",
        json_schema_extra=cli(RUN),
    )
    peer_idle_s: float = Field(
        120.0,
        gt=0.0,
        le=MAX_INTERVAL_S,
        description="Forget a vehicle silent for this many seconds (at most a day).",
        json_schema_extra=cli(RUN),
    )
    max_in_flight_bytes: int = Field(
        64 << 20,
        gt=0,
        description="Bytes held in flight per direction.",
        json_schema_extra=cli(RUN),
    )

    @model_validator(mode="after")
    def _one_rate_source(self) -> LinkSettings:
        for d in ("up", "down"):
            if getattr(self, f"{d}_trace") is not None and getattr(self, f"{d}_mbps") is not None:
                raise ValueError(f"give --{d}-trace or --{d}-mbps, not both")
        # ZeroMQ RADIO/DISH carries no source address, so replies need a configured address:
        # by default the vehicle's and the cloud's defaults.
        if self.vehicle_listen.startswith("zmq+udp:") and self.vehicle_peer is None:
            self.vehicle_peer = ZMQ_DEFAULT_VEHICLE_PEER
        if self.cloud.startswith("zmq+udp:") and self.cloud_listen is None:
            self.cloud_listen = ZMQ_DEFAULT_CLOUD_LISTEN
        self.check_keys(self.hmac_keys is not None)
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
