"""``bevsplit bench link``: the link model's speed, and the live shaper's rate accuracy and lateness.

Offline: offers per second through :class:`common.wire.link_model.LinkModel` in virtual time, and vectorised
``RateSchedule.time_to_send`` queries per second. Live: ``python -m link run`` as a subprocess with a
synthetic uplink trace x budget; this process offers UDP load above the trace's peak for a while and
sinks what comes out; the shaper's exit summary gives the per-second achieved rate against the trace
over the seconds its queue was busy (target: within 3%), and its own lateness (send time minus the
model's delivery time).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bevsplit.benchmarks.report import BenchError, emit
from common.adaptation.traces import synth_trace, write_csv
from common.net.status import request_status
from common.wire.link_model import LinkConfig, LinkModel, RateSchedule

ROOT = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 30.0  # the shaper's interpreter start-up on a loaded machine


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def offline_rows(n_offers: int = 200_000, n_queries: int = 1_000_000) -> list[dict[str, Any]]:
    trace = synth_trace(duration_s=654.0, seed=0)
    sched = RateSchedule.from_trace(trace, budget=0.5)
    model = LinkModel(LinkConfig(sched, delay_s=0.01, jitter_s=0.002, loss=0.01))
    t0 = time.perf_counter()
    for i in range(n_offers):
        model.offer(1200, i * 2e-4)
    offer_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    starts = rng.uniform(0, 2000, n_queries)
    bits = rng.uniform(0, 5e6, n_queries)
    t0 = time.perf_counter()
    sched.time_to_send(bits, starts)
    query_s = time.perf_counter() - t0
    return [
        {"measure": "LinkModel.offer (1200 B)", "value": n_offers / offer_s, "unit": "offers/s"},
        {
            "measure": "RateSchedule.time_to_send (vectorised)",
            "value": n_queries / query_s,
            "unit": "queries/s",
        },
    ]


def live(
    seconds: float, budget: float, mean_mbps: float, load_factor: float, size: int
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    trace = synth_trace(mean_mbps=mean_mbps, std_mbps=mean_mbps * 0.4, duration_s=10.0, seed=4)
    peak = float(trace.mbps.max()) * budget
    with tempfile.TemporaryDirectory() as tmp:
        tpath = Path(tmp) / "trace.csv"
        write_csv(trace, tpath)
        vport, cport = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_DGRAM)
        status = f"tcp://127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        sink.bind(("127.0.0.1", cport))
        sink.settimeout(0.5)
        cmd = [
            sys.executable, "-m", "link", "run", "--insecure",  # synthetic, unsigned datagrams
            "--vehicle-listen", f"udp://127.0.0.1:{vport}", "--cloud", f"udp://127.0.0.1:{cport}",
            "--up-trace", str(tpath), "--up-budget", str(budget), "--up-delay-ms", "10",
            "--up-queue-bytes", "200000", "--report-interval", "1000", "--status", status,
        ]  # fmt: skip
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        proc = subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        received = [0, 0]
        arrivals: list[float] = []
        stop = threading.Event()

        def drain() -> None:
            while not stop.is_set():
                try:
                    d, _ = sink.recvfrom(65536)
                except TimeoutError:
                    continue
                arrivals.append(time.time())
                received[0] += 1
                received[1] += len(d)

        rx = threading.Thread(target=drain, daemon=True)
        try:
            _wait_ready(status, proc)
            rx.start()
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            gap = size * 8 / (peak * load_factor * 1e6)
            payload = b"\x00" * size
            t0, n = time.monotonic(), 0
            while (now := time.monotonic()) - t0 < seconds:
                due = t0 + n * gap
                if now < due:
                    time.sleep(due - now)
                tx.sendto(payload, ("127.0.0.1", vport))
                n += 1
            tx.close()
            time.sleep(0.5)
        finally:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=20)
            stop.set()
            rx.join(2.0)
            sink.close()
    summary = json.loads(out)
    up = summary["up"]
    acc = up["rate_accuracy"]
    late = up["shaper_lateness"]
    added = up["added_latency"]
    sink_err = _sink_errors(summary, arrivals, size, delay_s=0.010)
    rows = [
        {"measure": "offered load", "value": peak * load_factor, "unit": "Mbit/s"},
        {"measure": "trace peak x budget", "value": peak, "unit": "Mbit/s"},
        {"measure": "busy seconds", "value": acc["busy_seconds"], "unit": "s"},
        {"measure": "rate error, mean |.|", "value": acc.get("mean_abs_error"), "unit": "ratio"},
        {"measure": "rate error, p95 |.|", "value": acc.get("p95_abs_error"), "unit": "ratio"},
        {"measure": "rate error, max |.|", "value": acc.get("max_abs_error"), "unit": "ratio"},
        {"measure": "busy seconds within 3%", "value": acc.get("within_3pct"), "unit": "share"},
        {
            "measure": "rate error at the sink, max |.|",
            "value": float(np.max(sink_err)) if sink_err.size else None,
            "unit": "ratio",
        },
        {"measure": "shaper lateness p50", "value": late.get("p50_ms"), "unit": "ms"},
        {"measure": "shaper lateness p95", "value": late.get("p95_ms"), "unit": "ms"},
        {"measure": "shaper lateness max", "value": late.get("max_ms"), "unit": "ms"},
        {"measure": "added latency p50 (queue+delay)", "value": added.get("p50_ms"), "unit": "ms"},
        {"measure": "forwarded", "value": up["forwarded"], "unit": "datagrams"},
        {"measure": "sink received", "value": received[0], "unit": "datagrams"},
        {"measure": "queue drops", "value": up["model"]["dropped"]["queue"], "unit": "datagrams"},
    ]
    return rows, summary


def _wait_ready(status: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        try:
            request_status(status, timeout_s=0.3)
            return
        except TimeoutError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise BenchError("the link shaper did not start") from None


def _sink_errors(
    summary: dict[str, Any], arrivals: list[float], size: int, delay_s: float
) -> np.ndarray:
    """Per busy second, |rate seen by the receiver / trace - 1|, the receiver's clock mapped onto
    the shaper's time axis (its start, plus the base delay): an outside check of the shaper's own
    per-second figures."""
    t = np.asarray(arrivals) - summary["started_unix"] - delay_s
    errs = []
    for second, _, trace_mbps, busy in summary["up"]["seconds"]["rows"]:
        if busy < 0.99 or trace_mbps <= 0:
            continue
        n = np.count_nonzero((t >= second) & (t < second + 1))
        errs.append(abs(n * size * 8 / 1e6 / trace_mbps - 1.0))
    return np.asarray(errs)


def run(
    json_out: Path | None = None,
    seconds: float = 10.0,
    budget: float = 0.5,
    mean_mbps: float = 20.0,
    load_factor: float = 1.5,
    size: int = 1200,
    skip_live: bool = False,
    offers: int = 200_000,
    queries: int = 1_000_000,
) -> list[dict[str, Any]]:
    if offers < 1 or queries < 1 or not seconds > 0:
        raise BenchError("--offers and --queries must be at least 1, --seconds above 0")
    rows = offline_rows(offers, queries)
    extra: dict[str, Any] = {}
    if not skip_live:
        live_rows, summary = live(seconds, budget, mean_mbps, load_factor, size)
        rows += live_rows
        extra["shaper_summary"] = summary
    emit("link model and live shaper", rows, json_out, extra)
    return rows
