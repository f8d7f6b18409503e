"""Command-line app of the cloud node (mounted as ``bevsplit cloud``)."""

from __future__ import annotations

from pathlib import Path

import typer

from common.cli.node import add_status_command, start_node, write_summary

app = typer.Typer(name="cloud", help="The cloud node.", no_args_is_help=True, add_completion=False)

EP = "Endpoints"
MODEL = "Model"
LIM = "Limits"
RUN = "Run"


@app.callback()
def _root() -> None:
    """The cloud node: the cloud part of the model for every vehicle, replies with CPMs."""


@app.command()
def serve(
    listen: str = typer.Option(
        None,
        help="Data plane: where frames arrive. Default: udp://0.0.0.0:6000.",
        rich_help_panel=EP,
    ),
    reply_to: str = typer.Option(
        None,
        help="Where replies go (udp: default the sender's address, i.e. the link's NAT port; "
        "zmq+udp: required).",
        rich_help_panel=EP,
    ),
    pub: str = typer.Option(
        None,
        help="PUB endpoint for CPMs, topic cpm/<vehicle>/, e.g. tcp://0.0.0.0:7201.",
        rich_help_panel=EP,
    ),
    status: str = typer.Option(
        None, help="Status REQ/REP endpoint, e.g. tcp://0.0.0.0:7200.", rich_help_panel=EP
    ),
    model: str = typer.Option(
        None,
        help="Model configuration: test, nano, tiny, small, base. Default: nano.",
        rich_help_panel=MODEL,
    ),
    checkpoint: Path = typer.Option(
        None, help="Official BEVFormer checkpoint (else random weights).", rich_help_panel=MODEL
    ),
    threads: int = typer.Option(None, help="Torch threads. Default: 1.", rich_help_panel=MODEL),
    hmac_keys: Path = typer.Option(
        None,
        help='JSON {"<vehicle id>": "<hex key>"}: then every frame needs its HMAC.',
        rich_help_panel=MODEL,
    ),
    cpm_max_bytes: int = typer.Option(
        None, help="Segment CPMs above this size.", rich_help_panel=MODEL
    ),
    max_vehicles: int = typer.Option(
        None, help="Vehicles at once. Default: 16.", rich_help_panel=LIM
    ),
    queue_depth: int = typer.Option(
        None,
        help="Frames waiting per vehicle; the oldest is dropped. Default: 2.",
        rich_help_panel=LIM,
    ),
    max_wait_ms: float = typer.Option(
        None,
        help="Frames waiting longer are stale and dropped. Default: 1000.",
        rich_help_panel=LIM,
    ),
    max_frame_mb: float = typer.Option(
        None, help="Largest frame. Default: 64.", rich_help_panel=LIM
    ),
    vehicle_buffer_mb: float = typer.Option(
        None, help="Incomplete-frame bytes held per vehicle. Default: 128.", rich_help_panel=LIM
    ),
    frame_timeout_s: float = typer.Option(
        None,
        "--frame-timeout",
        help="Give a frame up this long after its last fragment. Default: 0.5.",
        rich_help_panel=LIM,
    ),
    datagram_size: int = typer.Option(
        None, help="Reply datagram size in bytes. Default: 1400.", rich_help_panel=LIM
    ),
    duration_s: float = typer.Option(
        None, "--duration", help="Stop after this many seconds.", rich_help_panel=RUN
    ),
    summary: Path = typer.Option(
        None, help="Also write the exit summary (JSON) to this file.", rich_help_panel=RUN
    ),
) -> None:
    """Serve vehicles: reassemble and verify frames, run the cloud part, reply with the CPM.

    Every option is also an environment variable: BEVSPLIT_CLOUD_ + its name (LISTEN, MODEL, ...);
    flags win. Ctrl-C or SIGTERM stops it; the summary (JSON) goes to stdout.
    """
    from cloud.server import CloudServer, summary_json
    from cloud.settings import CloudSettings
    from common.net.transport import TransportError

    settings, server = start_node(
        "cloud",
        CloudSettings,
        locals(),
        CloudServer,
        (TransportError, ValueError, OSError, KeyError),
    )
    server.install_signal_handlers()
    server.warmup()
    write_summary(summary_json(server.run()), settings.summary)


add_status_command(app, "cloud", "tcp://127.0.0.1:7200")
