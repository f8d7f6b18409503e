"""``bevsplit demo``: cloud, link shaper and vehicle on 127.0.0.1, one command.

It starts the three nodes as separate processes (each with one torch thread, so two model-running
processes share this machine's two cores), waits for the cloud to answer its status request, runs
the vehicle for ``duration`` seconds, stops all three, and writes into the run folder:
``telemetry.jsonl`` and ``summary.json`` (the vehicle's), ``link.json`` and ``cloud.json`` (the
other two nodes' exit summaries), ``trace.csv`` (the uplink trace replayed), ``report.json`` and
``timeline.png`` (``bevsplit report``), and ``keys.json``: a fresh key for the vehicle (mode
0600), which the cloud and the vehicle take with ``--hmac-keys``, so every datagram of the demo is
authenticated.

Embedded defaults: the nano model with random weights, the shipped nano profile of this CPU,
synthetic six-camera scenes, and a synthetic uplink trace with the paper's Porto statistics (mean
25.8, std 12.1 Mbit/s) scaled by ``trace_scale``: the nano model's frames are megabytes (random
weights compress worse than trained features), so the trace is scaled up until the choice between
configurations is visible.

``vehicle_device``, ``cloud_device``: where each node's model computes (``--device`` of the node:
cpu, cuda or cuda:N), independently.

``engine``: ``auto`` (the default) runs the fastest engines available here,
:func:`~common.compute.base.fastest_engines`: ``onnx`` on both nodes (``torch-compiled``, with one
line saying so, when onnxruntime is absent); ``torch``, ``onnx`` or
``torch-compiled`` runs that engine on both (without ``--profile``, the vehicle takes the shipped
profile measured with its engines, :data:`SHIPPED_PROFILES`); ``emulated`` builds no model
(:mod:`common.compute.emulated`): both nodes draw their stage times from the profile (the cloud is
given the vehicle's ``--profile``), frames and replies have the profile's sizes. With
``--profile paper`` the demo runs the paper's regime by default (:func:`loop_defaults`: 10 Hz,
lat_max 100 ms, the ``last`` estimator) over a trace with the paper's Porto statistics as they are
(scale 1: mean 25.8, std 12.1 Mbit/s), so ``bevsplit demo --engine emulated --profile paper`` is
the paper's setting live. ``demo.json`` records the demo's and the link's settings and the trace's
start for ``bevsplit compare``.

``record`` (``--record mcap|rerun``): the vehicle keeps each reply's CPM bytes and writes
``run.mcap`` or ``run.rrd`` from the run folder when its loop has ended
(:mod:`common.cli.recording`). ``viewer`` (``--viewer rerun|rerun-web``): the demo follows the run
folder while the vehicle runs and logs each new frame to a Rerun viewer
(:class:`common.reports.rerun_export.LiveViewer`), in the demo's process, not the vehicle's.

Progress: while the vehicle runs, the demo tails the ``telemetry.jsonl`` it appends (one flushed
line per frame; :class:`common.reports.progress.TelemetryTail`) and asks the cloud and the link
for their status every :data:`NODE_POLL_S` seconds, and shows one status line
(:mod:`common.reports.progress`): rewritten on a terminal, a plain line every 5 s otherwise.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import ExitStack, suppress
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bevsplit.loop_defaults import LOOPS, NANO_LOOP, NANO_TRACE_SCALE, TRACE_SCALES
from common.adaptation.traces import load_trace, synth_trace, write_csv
from common.compute.base import ENGINES as NODE_ENGINES
from common.compute.base import fastest_engines
from common.compute.shipped_profiles import DEFAULT_PROFILE as DEFAULT_DEMO_PROFILE
from common.compute.shipped_profiles import default_profile
from common.datasets.metric_names import source_nds
from common.net.status import request_status
from common.net.transport import TransportError
from common.net.transport import free_port as free_port_outside_ephemeral
from common.reports.progress import ProgressPrinter, ProgressTracker, TelemetryTail
from common.reports.progress_bar import sample_progress
from common.wire.auth import generate_keys, write_key_file

#: Scale of the Porto trace in the demo for the nano model: mean 25.8 x 4 = 103 Mbit/s, std 48.
DEFAULT_TRACE_SCALE = NANO_TRACE_SCALE
#: The demo's model: the one a checkpoint trained on the bevsplit world ships for.
DEFAULT_MODEL = "micro"
#: The shipped checkpoint each model runs with when ``--checkpoint`` is not given (``random``:
#: random weights); models without one run random weights.
DEFAULT_CHECKPOINTS = {"micro": "micro-world"}
#: ``--checkpoint`` value for random weights.
RANDOM_WEIGHTS = "random"
__all__ = [
    "ENGINES",
    "DemoSettings",
    "default_trace_scale",
    "demo_settings",
    "loop_defaults",
    "run_demo",
    "shaper_accuracy",
]
#: ``--record`` formats and ``--viewer`` kinds (the names of :mod:`common.cli.recording` and
#: :mod:`common.reports.rerun_export`, which import optional packages).
RECORD_FORMATS = ("mcap", "rerun")
VIEWERS = ("rerun", "rerun-web")
#: The file of the demo's own settings in the run folder (``bevsplit compare`` reads it).
RUN_SETTINGS = "demo.json"


def default_trace_scale(profile: str | None) -> float:
    """The profile's scale of the Porto trace (:data:`~bevsplit.loop_defaults.TRACE_SCALES`: 1 for
    the paper's, 1.4 for the trained micro model's), else 4."""
    return TRACE_SCALES.get(profile or "", DEFAULT_TRACE_SCALE)


def loop_defaults(profile: str | None) -> dict[str, Any]:
    """``period_ms``, ``lat_max_ms`` and ``estimator`` when the demo is given none."""
    return dict(LOOPS.get(profile or "", NANO_LOOP))


@dataclass(frozen=True)
class DemoSettings:
    duration_s: float = 60.0
    out: Path = Path("runs/demo")
    trace: Path | None = None
    trace_scale: float | None = None  # default_trace_scale(profile)
    budget: float = 1.0
    period_ms: float = 2000.0
    lat_max_ms: float = 2000.0
    model: str = DEFAULT_MODEL
    #: The weights both nodes load (a file or a shipped name); None: random weights.
    checkpoint: str | None = None
    profile: str | None = None
    estimator: str = "ewma"
    #: The vehicle's ``--accuracy-tolerance`` (0: the paper's optPar).
    accuracy_tolerance: float = 0.0
    up_delay_ms: float = 5.0
    down_mbps: float = 50.0
    down_delay_ms: float = 5.0
    loss: float = 0.0
    seed: int = 0
    engine: str = "auto"
    vehicle_device: str = "cpu"  # where each node's model computes (model engines)
    cloud_device: str = "cpu"
    #: Scheduling of the three nodes: ``auto`` (:func:`node_priority`), ``realtime``,
    #: ``nice`` or ``normal``.
    priority: str = "auto"
    #: The nodes' data plane (:data:`DATA_PLANES`).
    data_plane: str = "zmq+udp"
    #: The vehicle's camera frames (:data:`common.world.source.SOURCES`) and their dataroot (None:
    #: the default world, rendered once and cached).
    source: str = "world"
    dataroot: Path | None = None
    #: ``--record``: the recording the vehicle writes when the run ends (``mcap``, ``rerun``), or
    #: none.
    record: str | None = None
    #: ``--viewer``: a Rerun viewer the demo streams the run to while it runs (``rerun``,
    #: ``rerun-web``), or none.
    viewer: str | None = None


#: The demo's ``--engine`` choices: ``auto`` (the fastest engines available) and the nodes'.
ENGINES: tuple[str, ...] = ("auto", *NODE_ENGINES)


def default_checkpoint(model: str, checkpoint: str | None) -> str | None:
    """What both nodes load: ``checkpoint`` as given (``random``: none), else the model's shipped
    one (:data:`DEFAULT_CHECKPOINTS`)."""
    if checkpoint == RANDOM_WEIGHTS:
        return None
    return checkpoint if checkpoint is not None else DEFAULT_CHECKPOINTS.get(model)


def node_engines(engine: str, say=print) -> tuple[str, str]:
    """The (vehicle, cloud) engines of the demo's ``engine`` (``auto``: the fastest here)."""
    if engine != "auto":
        return engine, engine
    vehicle, cloud, why = fastest_engines()
    if why:
        say(why)
    return vehicle, cloud


#: The data plane between the nodes: ZeroMQ's UDP transport (plain udp:// where the draft API is
#: missing: the nodes fall back and say so), or plain UDP (``--data-plane udp``).
DATA_PLANE = "zmq+udp"
DATA_PLANES = ("zmq+udp", "udp")


PRIORITIES = ("auto", "realtime", "nice", "normal")
#: The round-robin real-time priority (the lowest) and the niceness of raised nodes.
REALTIME_PRIORITY = 1
RAISED_NICE = -10


def node_priority(s: DemoSettings, node: str) -> str:
    """What ``auto`` means for ``node`` (vehicle, cloud or link): ``realtime`` for the emulated
    engine's nodes and for the link shaper; ``normal`` for the vehicle and the cloud of a model
    engine.

    The emulated nodes mostly wait (their compute is a timed wait), so a real-time priority costs
    the machine little, and it keeps their timing, which is what a live run measures, from the
    other jobs' load: on this shared 2-core machine at load average 7 to 11, nodes at the default
    priority woke tens of ms late (fragment trains arrived bunched: goodput samples off by 100 %
    and more; twice the simulated violation rate), and at niceness -10 still up to 20 ms late. The
    kernel's real-time throttling (95 % of each second by default) bounds what they can take.

    A model engine's vehicle and cloud compute flat out: they keep the default priority. The link
    shaper stands for the network, which in a car and a data centre is hardware of its own: it
    relays and waits, so it runs real-time, and the two computing nodes' load on the shared cores
    does not delay the datagrams it holds (the delay the run measures is the modelled link's)."""
    if s.priority != "auto":
        return s.priority
    return "realtime" if s.engine == "emulated" or node == "link" else "normal"


def _raise_priority(priority: str) -> None:
    """In the child before exec: real-time round robin, else a lower niceness, else nothing
    (``demo.json`` records what the vehicle got)."""
    if priority == "realtime":
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(REALTIME_PRIORITY))
            return
        except (OSError, AttributeError):
            pass  # not allowed here: try the niceness
    with suppress(OSError):
        os.nice(RAISED_NICE)


def scheduling_of(pid: int) -> dict[str, Any]:
    """The scheduling policy and niceness process ``pid`` runs with."""
    try:
        policy = os.sched_getscheduler(pid)
        nice = os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:  # exited already (its failure is reported elsewhere)
        return {"policy": None, "nice": None}
    names = {os.SCHED_OTHER: "other", os.SCHED_RR: "rr", os.SCHED_FIFO: "fifo"}
    return {"policy": names.get(policy, str(policy)), "nice": nice}


def demo_settings(
    *,
    profile: str | None = None,
    period_ms: float | None = None,
    lat_max_ms: float | None = None,
    estimator: str | None = None,
    trace_scale: float | None = None,
    accuracy_tolerance: float | None = None,
    **rest: Any,
) -> DemoSettings:
    """The demo's settings with the profile's defaults (:func:`loop_defaults`,
    :func:`default_trace_scale`) for what is not given."""
    if rest.get("priority", "auto") not in PRIORITIES:
        raise ValueError(
            f"--priority {str(rest['priority'])[:40]!r}: expected one of {', '.join(PRIORITIES)}"
        )
    if rest.get("data_plane", DATA_PLANE) not in DATA_PLANES:
        raise ValueError(
            f"--data-plane {str(rest['data_plane'])[:40]!r}: expected one of "
            f"{', '.join(DATA_PLANES)}"
        )
    if rest.get("record") not in (None, *RECORD_FORMATS):
        raise ValueError(
            f"--record {str(rest['record'])[:40]!r}: expected one of {', '.join(RECORD_FORMATS)}"
        )
    if rest.get("viewer") not in (None, *VIEWERS):
        raise ValueError(
            f"--viewer {str(rest['viewer'])[:40]!r}: expected one of {', '.join(VIEWERS)}"
        )
    model = rest.pop("model", DEFAULT_MODEL)
    rest["checkpoint"] = default_checkpoint(model, rest.get("checkpoint"))
    if profile is None and rest.get("engine", "auto") == "auto":
        # the profile of the engines the demo will run, so that its loop defaults follow it
        profile = default_profile(model, *node_engines("auto", say=lambda _line: None))
    elif profile is None:
        profile = default_profile(model, rest["engine"], rest["engine"])
    loop = loop_defaults(profile)
    return DemoSettings(
        model=model,
        profile=profile,
        period_ms=loop["period_ms"] if period_ms is None else period_ms,
        lat_max_ms=loop["lat_max_ms"] if lat_max_ms is None else lat_max_ms,
        estimator=loop["estimator"] if estimator is None else estimator,
        accuracy_tolerance=(
            loop.get("accuracy_tolerance", 0.0)
            if accuracy_tolerance is None
            else accuracy_tolerance
        ),
        trace_scale=default_trace_scale(profile) if trace_scale is None else trace_scale,
        **rest,
    )


def free_port() -> int:
    return free_port_outside_ephemeral(socket.SOCK_DGRAM)  # see common.net.transport.free_port


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Node:
    """A child process with its output in a log file; stopped with SIGTERM, then SIGKILL."""

    def __init__(
        self,
        name: str,
        args: list[str],
        log: Path,
        env: dict[str, str] | None = None,
        priority: str = "normal",
    ):
        self.name = name
        self.log_path = log
        self._log = log.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, *args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
            preexec_fn=(lambda: _raise_priority(priority)) if priority != "normal" else None,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text().splitlines()[-n:])
        except OSError:
            return ""


#: How often the demo asks the cloud and the link for their counters while the vehicle runs.
NODE_POLL_S = 2.0
#: How often the demo reads the vehicle's new telemetry lines.
TAIL_POLL_S = 0.25


def _wait_status(url: str, node: Node, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not node.alive():
            raise RuntimeError(f"the {node.name} node exited early:\n{node.tail()}")
        try:
            return request_status(url, timeout_s=0.5)
        except TimeoutError:
            time.sleep(0.2)
    raise RuntimeError(f"the {node.name} node did not answer its status request in {timeout_s:g} s")


def prepare_trace(s: DemoSettings) -> Path:
    s.out.mkdir(parents=True, exist_ok=True)
    dst = s.out / "trace.csv"
    if s.trace is not None:
        trace = load_trace(s.trace)
    else:
        base = synth_trace(seed=s.seed)
        scale = default_trace_scale(s.profile) if s.trace_scale is None else s.trace_scale
        trace = base.scaled(scale)
    write_csv(trace, dst)
    return dst


#: The demo's one vehicle (the vehicle node's default id).
DEMO_VEHICLE_ID = 1


def prepare_keys(s: DemoSettings) -> Path:
    """A fresh key file for the demo's vehicle in the run folder (replacing an older one)."""
    s.out.mkdir(parents=True, exist_ok=True)
    path = s.out / "keys.json"
    write_key_file(path, generate_keys([DEMO_VEHICLE_ID]), overwrite=True)
    return path


def _nodes_note(cloud_url: str, link_url: str) -> str:
    """``cloud 12 done, link 130 datagrams`` from the two nodes' status (``?``: no answer)."""
    parts = []
    for name, url, get in (
        ("cloud", cloud_url, lambda st: f"{int(st.get('processed', 0))} done"),
        ("link", link_url, lambda st: f"{int(st.get('up', {}).get('forwarded', 0))} datagrams"),
    ):
        try:
            parts.append(f"{name} {get(request_status(url, timeout_s=0.3))}")
        except (TimeoutError, TransportError, TypeError, ValueError, AttributeError):
            parts.append(f"{name} ?")
    return ", ".join(parts)


def open_viewer(s: DemoSettings, frame_flags: list[str], say=print):
    """The Rerun viewer the run streams to (``--viewer``), following the run folder."""
    # Lazy: rerun-sdk is the optional viz extra (checked before the nodes start).
    from common.reports.rerun_export import LiveViewer
    from common.reports.run_content import RunReader

    root = frame_flags[frame_flags.index("--dataroot") + 1] if "--dataroot" in frame_flags else None
    reader = RunReader(s.out, dataroot=Path(root) if root else None, lat_max_ms=s.lat_max_ms)
    live = LiveViewer(reader, str(s.viewer))
    say(f"streaming the run to the Rerun viewer{f' at {live.url}' if live.url else ''}")
    return live


def _watch_vehicle(
    s: DemoSettings, vehicle: Node, progress: ProgressPrinter | None, urls: tuple[str, str],
    live: Any = None,
) -> int | None:  # fmt: skip
    """Wait for the vehicle to exit, showing its progress (and streaming its frames to ``live``,
    a :class:`~common.reports.rerun_export.LiveViewer`); its exit code (``None``: it ran past
    the duration by 180 s)."""
    tail = TelemetryTail(s.out / "telemetry.jsonl")
    tracker = ProgressTracker(s.lat_max_ms, s.duration_s, source_nds(s.source))
    deadline = time.monotonic() + s.duration_s + 180
    note, polled = "vehicle warming up", -math.inf
    while True:
        rc = vehicle.proc.poll()
        for rec in tail.read_new():
            tracker.add(rec)
        if live is not None:
            live.poll()
        now = time.monotonic()
        if progress is not None:
            if tracker.frames and now - polled >= NODE_POLL_S:
                note, polled = _nodes_note(*urls), now
            progress.show(tracker.snapshot(time.time(), note), now, force=rc is not None)
        if rc is not None:
            break
        if now > deadline:
            break
        time.sleep(TAIL_POLL_S)
    if progress is not None:
        progress.close()
    if live is not None:
        live.poll()  # the last frames
        if (problem := live.close()) is not None:
            print(f"demo: {problem}", file=sys.stderr)
    return rc


def link_settings(s: DemoSettings) -> dict[str, Any]:
    """The link shaper's settings as the demo starts it (the simulation's names)."""
    return {
        "up_delay_ms": s.up_delay_ms,
        "loss": s.loss,
        "queue_bytes": 64 << 20,
        "down_mbps": s.down_mbps,
        "down_delay_ms": s.down_delay_ms,
    }


def write_run_settings(
    s: DemoSettings, trace: Path, trace_t0: float | None, scheduling: dict | None = None
) -> Path:
    """``demo.json``: the demo's settings, the link's, the trace (file and statistics) and when
    the link started it: what ``bevsplit compare`` needs beside the vehicle's summary."""
    doc = {
        "demo": {k: str(v) if isinstance(v, Path) else v for k, v in s.__dict__.items()},
        **link_settings(s),
        "profile": s.profile or DEFAULT_DEMO_PROFILE,
        "engine": s.engine,
        "trace": {"file": trace.name, "stats": load_trace(trace).stats()},
        "trace_t0": trace_t0,
        "node_priority": {
            "asked": {n: node_priority(s, n) for n in ("vehicle", "cloud", "link")},
            "vehicle_got": scheduling,
        },
        "load_average": list(os.getloadavg()),
    }
    path = s.out / RUN_SETTINGS
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def checkpoint_args(s: DemoSettings, engine: str) -> list[str]:
    """A node's ``--checkpoint`` flag (none for the emulated engine, which builds no model)."""
    if s.checkpoint is None or engine == "emulated":
        return []
    return ["--checkpoint", str(s.checkpoint)]


def prepare_frames(s: DemoSettings, vehicle_engine: str, say=print) -> list[str]:
    """The vehicle's frame flags; the default world is rendered here first (once, cached), so the
    vehicle starts on it at once."""
    if vehicle_engine == "emulated":
        return []  # no model, no frames: the profile is the compute
    # torch (the model's configuration, the world source): the emulated engine runs without it,
    # and the simulation and compare import this module for the emulated runs
    from common.perception.model.configs import get_config
    from common.world.source import resolve_dataroot

    size = tuple(get_config(s.model).original_size)
    with sample_progress("rendering the default world (once)", 1) as advance:
        root = resolve_dataroot(s.source, s.dataroot, size, advance)
    if root is None:
        return ["--source", s.source]
    say(f"camera frames: {s.source} at {root}")
    return ["--source", s.source, "--dataroot", str(root)]


def run_demo(
    s: DemoSettings, say=print, progress: ProgressPrinter | None = None,
    viewers: list | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Run the three nodes; returns the vehicle's summary with the link's and cloud's attached.
    ``progress`` shows the vehicle's progress while it runs; the Rerun viewer of ``--viewer`` is
    appended to ``viewers``, so that the caller keeps it (and its server) after the run."""
    vehicle_engine, cloud_engine = node_engines(s.engine, say)
    if s.profile is None:
        s = replace(s, profile=default_profile(s.model, vehicle_engine, cloud_engine))
    trace = prepare_trace(s)
    frames = prepare_frames(s, vehicle_engine, say)
    keys = prepare_keys(s)
    write_run_settings(s, trace, None)
    p_cloud, p_link, p_vehicle, p_reply = (free_port() for _ in range(4))
    dp = s.data_plane
    st_cloud, st_link, pub = free_tcp_port(), free_tcp_port(), free_tcp_port()
    py = ["-m"]
    with ExitStack() as stack:
        cloud = Node(
            "cloud",
            [*py, "cloud", "serve", "--listen", f"{dp}://127.0.0.1:{p_cloud}",
             "--reply-to", f"{dp}://127.0.0.1:{p_reply}",
             "--status", f"tcp://127.0.0.1:{st_cloud}", "--pub", f"tcp://127.0.0.1:{pub}",
             "--model", s.model, "--threads", "1", "--summary", str(s.out / "cloud.json"),
             "--hmac-keys", str(keys), "--engine", cloud_engine, "--device", s.cloud_device,
             "--profile", s.profile or DEFAULT_DEMO_PROFILE, "--seed", str(s.seed),
             *checkpoint_args(s, cloud_engine)],
            s.out / "cloud.log", priority=node_priority(s, "cloud"),
        )  # fmt: skip
        stack.callback(cloud.stop)
        link_args = [*py, "link", "run", "--vehicle-listen", f"{dp}://127.0.0.1:{p_link}",
                     "--vehicle-peer", f"{dp}://127.0.0.1:{p_vehicle}",
                     "--cloud", f"{dp}://127.0.0.1:{p_cloud}",
                     "--cloud-listen", f"{dp}://127.0.0.1:{p_reply}", "--status", f"tcp://127.0.0.1:{st_link}",
                     "--up-trace", str(trace), "--up-budget", str(s.budget),
                     "--up-delay-ms", str(s.up_delay_ms), "--up-loss", str(s.loss),
                     "--up-queue-bytes", str(link_settings(s)["queue_bytes"]),
                     "--down-mbps", str(s.down_mbps), "--down-delay-ms", str(s.down_delay_ms),
                     "--seed", str(s.seed), "--summary", str(s.out / "link.json"),
                     "--hmac-keys", str(keys)]  # fmt: skip
        what = (f"{s.model}, {cloud_engine} engine" if cloud_engine != "emulated"
                else f"emulated, {s.profile or DEFAULT_DEMO_PROFILE}")  # fmt: skip
        say(f"starting the cloud ({what}) and the link shaper on 127.0.0.1 ...")
        _wait_status(f"tcp://127.0.0.1:{st_cloud}", cloud, timeout_s=120)
        link = Node("link", link_args, s.out / "link.log", priority=node_priority(s, "link"))
        stack.callback(link.stop)
        status = _wait_status(f"tcp://127.0.0.1:{st_link}", link, timeout_s=30)
        trace_t0 = time.time() - float(status.get("uptime_s", 0.0))
        write_run_settings(s, trace, trace_t0)
        vehicle_args = [*py, "vehicle", "run", "--cloud", f"{dp}://127.0.0.1:{p_link}",
                        "--listen", f"{dp}://127.0.0.1:{p_vehicle}",
                        "--duration", str(s.duration_s), "--period-ms", str(s.period_ms),
                        "--lat-max-ms", str(s.lat_max_ms), "--model", s.model,
                        "--estimator", s.estimator, "--threads", "1", "--seed", str(s.seed),
                        "--accuracy-tolerance", repr(s.accuracy_tolerance),
                        "--out", str(s.out), "--trace", str(trace), "--budget", str(s.budget),
                        "--trace-t0", repr(trace_t0), "--hmac-keys", str(keys),
                        "--vehicle-id", str(DEMO_VEHICLE_ID), "--engine", vehicle_engine,
                        "--device", s.vehicle_device]  # fmt: skip
        vehicle_args += checkpoint_args(s, vehicle_engine)
        if s.profile:
            vehicle_args += ["--profile", s.profile]
        if s.record:
            vehicle_args += ["--record", s.record]
        vehicle_args += frames
        say(f"running the vehicle for {s.duration_s:g} s (period {s.period_ms:g} ms, "
            f"lat_max {s.lat_max_ms:g} ms) ...")  # fmt: skip
        for name in ("telemetry.jsonl", "accuracy.jsonl", "cpm.jsonl"):
            (s.out / name).unlink(missing_ok=True)  # a former run's: not this progress
        live = open_viewer(s, frames, say) if s.viewer else None
        if live is not None and viewers is not None:
            viewers.append(live)
        vehicle = Node(
            "vehicle", vehicle_args, s.out / "vehicle.log", priority=node_priority(s, "vehicle")
        )
        got = scheduling_of(vehicle.proc.pid)
        stack.callback(vehicle.stop)
        rc = _watch_vehicle(
            s,
            vehicle,
            progress,
            (f"tcp://127.0.0.1:{st_cloud}", f"tcp://127.0.0.1:{st_link}"),
            live,
        )
        if rc != 0:
            raise RuntimeError(f"the vehicle node failed (exit {rc}):\n{vehicle.tail()}")
    write_run_settings(s, trace, trace_t0, got)  # with the load average at the end
    summary = json.loads((s.out / "summary.json").read_text())
    for name in ("link", "cloud"):
        path = s.out / f"{name}.json"
        if path.is_file():
            summary[name] = json.loads(path.read_text())
    return summary


def shaper_accuracy(link_summary: dict[str, Any], min_busy: float = 0.2) -> dict[str, Any]:
    """Achieved uplink rate against the trace, per second.

    The demo's traffic comes in bursts (one frame per cycle), so few seconds are busy throughout;
    for every second the serialiser was busy at least ``min_busy`` of the time, the rate while busy
    (bits sent / busy time) is compared with the trace's rate in that second.
    """
    rows = link_summary.get("up", {}).get("seconds", {}).get("rows", [])
    used = [r for r in rows if r[3] >= min_busy and r[2] > 0]
    errs = [abs(r[1] / r[3] - r[2]) / r[2] for r in used]
    full = [abs(r[1] - r[2]) / r[2] for r in rows if r[3] >= 0.99 and r[2] > 0]
    return {
        "seconds_compared": len(used),
        "min_busy_fraction": min_busy,
        "mean_rel_error": sum(errs) / len(errs) if errs else None,
        "max_rel_error": max(errs) if errs else None,
        "within_3pct": sum(e <= 0.03 for e in errs) / len(errs) if errs else None,
        "fully_busy_seconds": len(full),
        "fully_busy_max_rel_error": max(full) if full else None,
    }
