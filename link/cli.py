"""Command-line app of the link node (mounted as ``bevsplit link``)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from common.cli.node import add_status_command, start_node, write_summary

app = typer.Typer(name="link", help="The link node.", no_args_is_help=True, add_completion=False)


@app.callback()
def _root() -> None:
    """The link shaper: relays datagrams between vehicles and the cloud through a modelled link."""


UP = "Uplink (vehicle -> cloud)"
DOWN = "Downlink (cloud -> vehicle)"
EP = "Endpoints"
RUN = "Run"


@app.command()
def run(
    vehicle_listen: str = typer.Option(
        None, help="Where vehicles send to. Default: udp://0.0.0.0:5000.", rich_help_panel=EP
    ),
    vehicle_peer: str = typer.Option(
        None,
        help="Downlink destination (udp: default the sender's address; zmq+udp: required).",
        rich_help_panel=EP,
    ),
    cloud: str = typer.Option(
        None, help="The cloud node's address. Default: udp://127.0.0.1:6000.", rich_help_panel=EP
    ),
    cloud_listen: str = typer.Option(
        None,
        help="Local address the cloud replies to (udp: default one ephemeral port per vehicle; zmq+udp: required).",
        rich_help_panel=EP,
    ),
    status: str = typer.Option(
        None, help="Status REQ/REP endpoint, e.g. tcp://127.0.0.1:7100.", rich_help_panel=EP
    ),
    up_trace: Path = typer.Option(
        None, help="Uplink trace file (csv, mahimahi, gnettrack).", rich_help_panel=UP
    ),
    up_format: str = typer.Option(
        None, help="Trace format (default: detected).", rich_help_panel=UP
    ),
    up_column: str = typer.Option(None, help="G-NetTrack column.", rich_help_panel=UP),
    up_budget: float = typer.Option(
        None, help="Fraction of the trace's rate. Default: 1.0.", rich_help_panel=UP
    ),
    up_mbps: float = typer.Option(
        None, help="Fixed rate instead of a trace (neither: unshaped).", rich_help_panel=UP
    ),
    up_delay_ms: float = typer.Option(
        None, help="Base one-way delay. Default: 0.", rich_help_panel=UP
    ),
    up_jitter_ms: float = typer.Option(
        None, help="Extra delay, uniform in [0, jitter]. Default: 0.", rich_help_panel=UP
    ),
    up_loss: float = typer.Option(
        None, help="Random loss probability. Default: 0.", rich_help_panel=UP
    ),
    up_queue_bytes: int = typer.Option(
        None, help="Drop-tail queue limit. Default: 1000000.", rich_help_panel=UP
    ),
    down_trace: Path = typer.Option(None, rich_help_panel=DOWN),
    down_format: str = typer.Option(None, rich_help_panel=DOWN),
    down_column: str = typer.Option(None, rich_help_panel=DOWN),
    down_budget: float = typer.Option(None, rich_help_panel=DOWN),
    down_mbps: float = typer.Option(None, rich_help_panel=DOWN),
    down_delay_ms: float = typer.Option(None, rich_help_panel=DOWN),
    down_jitter_ms: float = typer.Option(None, rich_help_panel=DOWN),
    down_loss: float = typer.Option(None, rich_help_panel=DOWN),
    down_queue_bytes: int = typer.Option(None, rich_help_panel=DOWN),
    loop: bool = typer.Option(
        None, "--loop/--no-loop", help="Loop the traces. Default: loop.", rich_help_panel=RUN
    ),
    seed: int = typer.Option(
        None, help="Seed of loss and jitter. Default: 0.", rich_help_panel=RUN
    ),
    duration_s: float = typer.Option(
        None, "--duration", help="Stop after this many seconds.", rich_help_panel=RUN
    ),
    report_interval_s: float = typer.Option(
        None, "--report-interval", help="Seconds between reports. Default: 5.", rich_help_panel=RUN
    ),
    summary: Path = typer.Option(
        None, help="Also write the exit summary (JSON) to this file.", rich_help_panel=RUN
    ),
    max_peers: int = typer.Option(
        None, help="Vehicles tracked at once. Default: 64.", rich_help_panel=RUN
    ),
) -> None:
    """Relay datagrams both ways through the modelled uplink and downlink, in real time.

    Every option is also an environment variable: BEVSPLIT_LINK_ + its name (UP_MBPS, CLOUD, ...);
    flags win. Traces replay from the shaper's start. Ctrl-C or SIGTERM stops it; the summary (JSON)
    goes to stdout and, with --summary, to a file.
    """
    from common.net.transport import TransportError
    from link.settings import LinkSettings
    from link.shaper import Shaper

    settings, shaper = start_node(
        "link", LinkSettings, locals(), Shaper, (TransportError, ValueError, OSError)
    )
    shaper.install_signal_handlers()
    write_summary(json.dumps(shaper.run(), indent=2), settings.summary)


add_status_command(app, "link", "tcp://127.0.0.1:7100")
