"""The settings of ``bevsplit simulate`` (pydantic): one field per option, as the nodes' settings.

Kept apart from :mod:`bevsplit.simulation` so that the command's flags can be generated at start-up
without importing the simulation (and torch through the CPM and pipeline modules).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from bevsplit.loop_defaults import LOOPS, PAPER_LOOP
from common.adaptation.cells import CELLS
from common.adaptation.keys import Precision
from common.cli.meta import cli

LINK = "Links"
RUN = "Run"
LOOP = "Perception loop"
#: The most simulated seconds, vehicles and workers one run takes (bounds, not targets).
MAX_DURATION_S = 7 * 86400.0
MAX_VEHICLES = 100_000


class SimSettings(BaseSettings):
    """What ``bevsplit simulate`` takes (the demo's and the nodes' names); the command's flags and
    ``BEVSPLIT_SIMULATE_*`` variables are generated from these fields (:mod:`common.cli.options`)."""

    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_SIMULATE_", extra="forbid", allow_inf_nan=False, frozen=True
    )

    duration_s: float = Field(
        30.0, gt=0, le=MAX_DURATION_S, description="Simulated seconds each vehicle runs (at most a week).",
        json_schema_extra=cli(RUN, "--duration"),
    )  # fmt: skip
    profile: str = Field(
        "paper", description="Profile the emulated engine runs (name or JSON file).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    trace: Path | None = Field(
        None, description="Uplink trace (default: the paper's Porto statistics x --trace-scale).",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    trace_cell: str | None = Field(
        None, description="Uplink from the cell catalogue (bevsplit trace list: LTE and 5G cells "
        "synthesised from published recordings) instead of --trace.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    trace_offset_s: float = Field(
        0.0, ge=0, le=MAX_DURATION_S, description="Start the uplink trace this many seconds in "
        "(it loops).", json_schema_extra=cli(LINK),
    )  # fmt: skip
    trace_scale: float | None = Field(
        None, gt=0, le=1000,
        description="Scale of the default synthetic trace (default: 1 with --profile paper, else 4, as the demo).",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    budget: float = Field(
        1.0, gt=0, le=1000, description="Bandwidth budget: the fraction of the trace available.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    period_ms: float = Field(
        PAPER_LOOP["period_ms"], ge=1, le=86_400_000, description="Camera cycle of the vehicles (1 ms to a day; default: the demo's loop for a shipped profile, e.g. 250 ms for micro-world-cpu-onnx, else the paper's).",
        json_schema_extra=cli(LOOP),
    )  # fmt: skip
    lat_max_ms: float = Field(
        PAPER_LOOP["lat_max_ms"], gt=0, le=3_600_000, description="Latency bound (deadline per frame; at most an hour; default: the demo's loop for a shipped profile, else the paper's).",
        json_schema_extra=cli(LOOP),
    )  # fmt: skip
    estimator: Literal["oracle", "last", "ewma", "harmonic", "conservative"] = Field(
        PAPER_LOOP["estimator"],
        description="Bandwidth estimator (default: the demo's for a shipped profile, else the paper-scale demo's).",
        json_schema_extra=cli(LOOP),
    )
    accuracy_tolerance: float = Field(
        0.0, ge=0, le=1, description="Accuracies closer than this count as equal (bevsplit's extension of optPar: among them the lowest-latency configuration within the bound is taken); 0, the default, is the paper's optPar; at most 1.",
        json_schema_extra=cli(LOOP),
    )  # fmt: skip
    prior_mbps: float = Field(
        10.0, ge=0, le=1e6, description="Bandwidth assumed before the first sample.",
        json_schema_extra=cli(LOOP),
    )  # fmt: skip
    mode: Literal["adaptive", "static"] = Field(
        "adaptive", description="adaptive (optPar) or static (with --split).",
        json_schema_extra=cli(LOOP),
    )  # fmt: skip
    split: int | None = Field(
        None,
        ge=1,
        description="Static mode: backbone blocks on board.",
        json_schema_extra=cli(LOOP),
    )
    precision: Precision = Field(
        "fp16", description="Static mode: the precision.", json_schema_extra=cli(LOOP)
    )
    vehicles: int = Field(
        1, ge=1, le=MAX_VEHICLES, description="Vehicles (each with its own link, or in one cell: --cell).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    cell: Literal["separate", "shared"] = Field(
        "separate",
        description="separate: a link per vehicle, each at the trace's rate; shared: one cell whose "
        "trace the vehicles share (per-vehicle queues served round-robin), up and down.",
        json_schema_extra=cli(LINK),
    )
    cells: int = Field(
        1, ge=1, le=MAX_VEHICLES, description="With --cell shared: the vehicles split into this "
        "many cells of equal size, cell k's uplink trace k/cells of its duration in, one cloud.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    cell_model: Literal["packet", "flow"] = Field(
        "packet",
        description="With --cell shared: packet (every datagram served round-robin) or flow "
        "(fragment trains as fluid flows: processor sharing, events per train; much faster).",
        json_schema_extra=cli(LINK),
    )
    workers: int = Field(
        1, ge=1, le=4096, description="The cloud's compute slots.", json_schema_extra=cli(RUN)
    )
    adaptation: Literal["independent", "coordinated"] = Field(
        "independent",
        description="independent: each vehicle adapts on its own; coordinated: the cloud's cell "
        "allocator gives each vehicle a share of the cell and a turn (cloud/allocator.py).",
        json_schema_extra=cli(RUN),
    )
    up_delay_ms: float = Field(
        5.0, ge=0, le=3_600_000, description="Uplink base delay.", json_schema_extra=cli(LINK)
    )
    up_jitter_ms: float = Field(
        0.0, ge=0, le=3_600_000, description="Uplink jitter (uniform).", json_schema_extra=cli(LINK)
    )
    loss: float = Field(
        0.0, ge=0, le=1, description="Random uplink loss rate.", json_schema_extra=cli(LINK)
    )
    queue_bytes: int = Field(
        64 << 20, ge=1, le=1 << 40, description="Drop-tail queue limit of each link direction (per vehicle in a cell), bytes.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    down_mbps: float = Field(
        50.0, gt=0, le=1e6, description="Downlink rate, Mbit/s (without --down-trace).",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    down_trace: Path | None = Field(
        None, description="Downlink trace (csv, mahimahi, gnettrack) instead of --down-mbps.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    down_budget: float = Field(
        1.0, gt=0, le=1000, description="Fraction of the downlink trace available.",
        json_schema_extra=cli(LINK),
    )  # fmt: skip
    down_delay_ms: float = Field(
        5.0, ge=0, le=3_600_000, description="Downlink base delay.", json_schema_extra=cli(LINK)
    )
    down_jitter_ms: float = Field(
        0.0, ge=0, le=3_600_000, description="Downlink jitter.", json_schema_extra=cli(LINK)
    )
    down_loss: float = Field(
        0.0, ge=0, le=1, description="Random downlink loss rate.", json_schema_extra=cli(LINK)
    )
    queue_depth: int = Field(
        2, ge=1, le=1024, description="Frames waiting per vehicle at the cloud (oldest dropped).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    max_wait_ms: float = Field(
        1000.0, gt=0, le=3_600_000, description="A frame waiting longer than this is stale.",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    seed: int = Field(
        0, ge=0, description="Seed of the trace, the stage times and the links.",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    out: Path = Field(Path("runs/simulate"), description="Run folder.", json_schema_extra=cli(RUN))
    record: Literal["mcap", "rerun"] | None = Field(
        None,
        description="Also write each vehicle's run as run.mcap (mcap: Foxglove's schemas) or "
        "run.rrd (rerun): its time series (a simulation has no images). Needs the viz extra.",
        json_schema_extra=cli(RUN),
    )

    @model_validator(mode="before")
    @classmethod
    def _profile_loop(cls, data: object) -> object:
        """The loop options not given take the demo's loop of a shipped profile
        (:data:`~bevsplit.loop_defaults.LOOPS`), so ``simulate --profile P`` runs what ``demo``
        runs on P; a profile without one keeps the fields' defaults (the paper's loop)."""
        if not isinstance(data, dict):
            return data
        loop = LOOPS.get(str(data.get("profile", "paper")), {})
        return {**{k: v for k, v in loop.items() if k in cls.model_fields}, **data}

    @model_validator(mode="after")
    def _check(self) -> SimSettings:
        if self.mode == "static" and self.split is None:
            raise ValueError("static mode needs --split")
        if self.cells > self.vehicles:
            raise ValueError(f"--cells {self.cells} is more than the {self.vehicles} vehicles")
        if self.cells > 1 and self.cell != "shared":
            raise ValueError("--cells needs --cell shared (separate links have no cells)")
        if self.trace_cell is not None and self.trace is not None:
            raise ValueError("--trace-cell and --trace name two uplinks: give one")
        if self.trace_cell is not None and self.trace_cell not in CELLS:
            raise ValueError(
                f"--trace-cell {self.trace_cell[:60]!r} is not in the catalogue ({', '.join(CELLS)})"
            )
        return self
