"""Command-line app of the vehicle node (mounted as ``bevsplit vehicle``)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from common.cli.node import add_status_command, start_node

app = typer.Typer(
    name="vehicle", help="The vehicle node.", no_args_is_help=True, add_completion=False
)

EP = "Endpoints"
LOOP = "Perception loop"
MODEL = "Model and frames"
OUT = "Output and ground truth"


@app.callback()
def _root() -> None:
    """The vehicle node: the perception loop, split between the vehicle and the cloud."""


@app.command()
def run(
    cloud: str = typer.Option(
        None,
        help="Where frames go: the link shaper (or the cloud). Default: udp://127.0.0.1:5000.",
        rich_help_panel=EP,
    ),
    listen: str = typer.Option(
        None,
        help="Local address for replies (udp: default ephemeral; zmq+udp: required).",
        rich_help_panel=EP,
    ),
    status: str = typer.Option(
        None, help="Status REQ/REP endpoint, e.g. tcp://127.0.0.1:7300.", rich_help_panel=EP
    ),
    vehicle_id: int = typer.Option(None, help="This vehicle's id. Default: 1.", rich_help_panel=EP),
    hmac_key: str = typer.Option(
        None, help="Pre-shared key (hex) to sign frames with HMAC-SHA256.", rich_help_panel=EP
    ),
    datagram_size: int = typer.Option(
        None, help="Datagram size in bytes (<= 8190). Default: 1400.", rich_help_panel=EP
    ),
    send_rate_mbps: float = typer.Option(
        None,
        "--send-rate-mbps",
        help="Pace fragment trains at this rate (0: off). Default: 500.",
        rich_help_panel=EP,
    ),
    period_ms: float = typer.Option(
        None, "--period-ms", help="Camera cycle. Default: 1000.", rich_help_panel=LOOP
    ),
    lat_max_ms: float = typer.Option(
        None, "--lat-max-ms", help="Latency bound per frame. Default: 1000.", rich_help_panel=LOOP
    ),
    mode: str = typer.Option(
        None,
        help="static (Algorithm 1) or adaptive (Algorithm 4). Default: adaptive.",
        rich_help_panel=LOOP,
    ),
    split: int = typer.Option(None, help="Static mode: blocks run on board.", rich_help_panel=LOOP),
    precision: str = typer.Option(
        None, help="Static mode: fp32, fp16 or fp8. Default: fp16.", rich_help_panel=LOOP
    ),
    estimator: str = typer.Option(
        None,
        help="oracle (needs --trace), last, ewma, harmonic, conservative. Default: ewma.",
        rich_help_panel=LOOP,
    ),
    prior_mbps: float = typer.Option(
        None, help="Bandwidth assumed before the first sample. Default: 10.", rich_help_panel=LOOP
    ),
    profile: str = typer.Option(
        None,
        help="Profile name or JSON file. Default: nano-cpu if shipped, else paper.",
        rich_help_panel=LOOP,
    ),
    correct: bool = typer.Option(
        None,
        "--correct/--no-correct",
        help="Correct the profile online. Default: on.",
        rich_help_panel=LOOP,
    ),
    correction_alpha: float = typer.Option(
        None,
        help="Weight of a new measurement in the correction. Default: 0.3.",
        rich_help_panel=LOOP,
    ),
    fallback_after: int = typer.Option(
        None, help="Silent cycles before running onboard. Default: 5.", rich_help_panel=LOOP
    ),
    max_backoff: int = typer.Option(
        None,
        help="Adaptive: most periods a configuration is left out after lost frames "
        "(0: never). Default: 64.",
        rich_help_panel=LOOP,
    ),
    frames: int = typer.Option(None, help="Stop after this many frames.", rich_help_panel=LOOP),
    duration_s: float = typer.Option(
        None, "--duration", help="Stop after this many seconds.", rich_help_panel=LOOP
    ),
    model: str = typer.Option(
        None, help="test, nano, tiny, small, base. Default: nano.", rich_help_panel=MODEL
    ),
    checkpoint: Path = typer.Option(
        None, help="Official BEVFormer checkpoint.", rich_help_panel=MODEL
    ),
    threads: int = typer.Option(None, help="Torch threads. Default: 1.", rich_help_panel=MODEL),
    dataroot: Path = typer.Option(
        None, help="nuScenes dataroot (else synthetic six-camera scenes).", rich_help_panel=MODEL
    ),
    nuscenes_version: str = typer.Option(None, help="e.g. v1.0-mini.", rich_help_panel=MODEL),
    seed: int = typer.Option(
        None, help="Seed of the synthetic scenes. Default: 0.", rich_help_panel=MODEL
    ),
    decode_cpm: bool = typer.Option(
        None,
        "--decode-cpm/--no-decode-cpm",
        help="Decode received CPMs. Default: on.",
        rich_help_panel=MODEL,
    ),
    out: Path = typer.Option(
        None,
        help="Run folder: telemetry.jsonl, summary.json. Default: runs/vehicle.",
        rich_help_panel=OUT,
    ),
    trace: Path = typer.Option(
        None,
        help="The uplink trace the link replays (records the true bandwidth).",
        rich_help_panel=OUT,
    ),
    trace_format: str = typer.Option(None, help="csv, mahimahi, gnettrack.", rich_help_panel=OUT),
    trace_column: str = typer.Option(None, help="G-NetTrack column.", rich_help_panel=OUT),
    budget: float = typer.Option(
        None, help="The link's budget fraction. Default: 1.", rich_help_panel=OUT
    ),
    trace_t0: float = typer.Option(
        None,
        help="UNIX time the link started the trace. Default: the vehicle's start.",
        rich_help_panel=OUT,
    ),
    trace_loop: bool = typer.Option(
        None,
        "--trace-loop/--no-trace-loop",
        help="The link loops the trace. Default: yes.",
        rich_help_panel=OUT,
    ),
) -> None:
    """Run the perception loop against the cloud (through the link shaper).

    Every option is also an environment variable: BEVSPLIT_VEHICLE_ + its name (CLOUD, PERIOD_MS,
    ...); flags win. Writes OUT/telemetry.jsonl (one line per frame) and OUT/summary.json, and
    prints the summary. Ctrl-C or SIGTERM stops it (the summary is still written).
    """
    from common.adaptation.profile import ProfileError
    from common.net.transport import TransportError
    from vehicle.node import VehicleNode
    from vehicle.settings import VehicleSettings

    _, node = start_node(
        "vehicle",
        VehicleSettings,
        locals(),
        VehicleNode,
        (ProfileError, TransportError, ValueError, OSError, KeyError),
    )
    node.install_signal_handlers()
    node.warmup()
    summary = node.run()
    brief = {k: v for k, v in summary.items() if k not in ("node", "settings", "estimates")}
    typer.echo(json.dumps(brief, indent=2))


add_status_command(app, "vehicle", "tcp://127.0.0.1:7300")
