"""Benchmarks of the live system (issue 7).

- ``overhead``: the system's own cost per frame on an unshaped link: a vehicle node talks to a cloud
  node directly over 127.0.0.1 (no shaper; loopback is the link) and, per delivered frame,
  ``overhead = e2e - vehicle compute - cloud compute - ideal transfer``, where the computes are the
  stages both nodes time (backbone, clip, quantize, compress; decompress, head, CPM) and the ideal
  transfer is the frame's bytes at the vehicle's pacing rate (``--send-rate-mbps``, the narrowest
  point of an unshaped loopback path; 0 = unpaced, ideal transfer 0), so the overhead is everything
  else: fragmenting, socket I/O, reassembly, scheduling, the reply, and Python. The period must exceed a
  frame's compute so that frames do not queue at the cloud (that would be load, not overhead).
  Target: under 5 ms.
- ``throughput``: cloud frames/s with 1, 2 and 4 vehicles. A vehicle here is a load generator
  that replays one pre-encoded frame (a real one, from the vehicle pipeline) with its own vehicle
  id, keeping one frame in flight (it sends the next when the reply comes or after a timeout), so
  the cloud's processing rate is measured without the vehicles' model compute competing for the
  cores.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevsplit.benchmarks.report import BenchError, emit
from bevsplit.demo import free_port, free_tcp_port
from common.net.status import request_status
from common.net.transport import open_endpoint
from common.perception.model import build_model
from common.perception.pipeline import VehiclePipeline
from common.wire.fragments import Fragmenter, FrameComplete, Reassembler
from common.wire.reply import decode_reply

VEHICLE_COUNTS = (1, 2, 4)  # load generators of the throughput runs
SEND_RATES_MBPS = (500.0, 0.0)  # the vehicle's pacing in the overhead runs (0: unpaced)


def _cloud(model: str, port: int, status: int, log: Path, queue_depth: int = 2) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cloud", "serve", "--listen", f"udp://127.0.0.1:{port}",
         "--status", f"tcp://127.0.0.1:{status}", "--model", model, "--threads", "1",
         "--queue-depth", str(queue_depth), "--max-wait-ms", "5000",
         "--insecure"],  # the load generators send unsigned frames (their overhead measured alone)
        stdout=log.open("w"), stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("the cloud node exited")
        try:
            request_status(url, timeout_s=0.5)
            return
        except TimeoutError:
            pass
    raise RuntimeError("the cloud node did not start")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def overhead(
    model: str, frames: int, split: int, precision: str, period_ms: float, send_rate_mbps: float,
    record: str | None = None,
) -> dict:  # fmt: skip
    """``record``: the vehicle runs with ``--record`` (it keeps each reply's CPM bytes while it
    runs and writes the recording after its loop); the row also says how long that took."""
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        port, status = free_port(), free_tcp_port()
        cloud = _cloud(model, port, status, tmpd / "cloud.log")
        try:
            _wait_ready(f"tcp://127.0.0.1:{status}", cloud)
            out = tmpd / "run"
            subprocess.run(
                [sys.executable, "-m", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{port}",
                 "--mode", "static", "--split", str(split), "--precision", precision,
                 "--frames", str(frames), "--period-ms", str(period_ms), "--lat-max-ms", "5000",
                 "--model", model, "--threads", "1", "--out", str(out),
                 "--send-rate-mbps", str(send_rate_mbps), "--insecure",
                 *(["--record", record] if record else [])],
                check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
            )  # fmt: skip
            recs = [json.loads(x) for x in (out / "telemetry.jsonl").read_text().splitlines()]
            recording = out / "run.mcap"
            export_s = (
                recording.stat().st_mtime - (out / "summary.json").stat().st_mtime
                if record and recording.is_file()
                else None
            )
            recording_mb = recording.stat().st_size / 1e6 if export_s is not None else None
        finally:
            _stop(cloud)
    ok = [r for r in recs if not r["lost"] and r.get("e2e_ms") is not None][1:]  # first: warm-up
    ideal = [r["bytes"] * 8 / (send_rate_mbps * 1e3) if send_rate_mbps > 0 else 0.0 for r in ok]
    over = np.array(
        [
            r["e2e_ms"] - (r["local_ms"] or 0) - (r["cloud_ms"] or 0) - t
            for r, t in zip(ok, ideal, strict=True)
        ]
    )
    e2e = np.array([r["e2e_ms"] for r in ok])
    pacing = f"paced at {send_rate_mbps:g} Mbit/s" if send_rate_mbps > 0 else "unpaced"
    recording = f", --record {record}" if record else ""
    return {
        "benchmark": f"overhead per frame, {model} split={split},{precision}, unshaped loopback, "
        f"{pacing}{recording}",
        "record": record,
        "recording_after_loop_s": export_s,
        "recording_MB": recording_mb,
        "frames": len(ok),
        "e2e_p50_ms": float(np.median(e2e)),
        "ideal_transfer_p50_ms": float(np.median(ideal)),
        "overhead_p50_ms": float(np.median(over)),
        "overhead_mean_ms": float(over.mean()),
        "overhead_p95_ms": float(np.percentile(over, 95)),
        "target": "< 5 ms",
    }


def throughput(
    model: str, vehicles: int, seconds: float, split: int, precision: str, pool: int
) -> dict:
    """Replies per second from one cloud serving ``vehicles`` load generators."""
    torch.set_num_threads(1)
    m = build_model(model)
    inputs = m.example_inputs(seed=0)
    ids = list(range(1, vehicles + 1))
    # Frames carry their sequence number, which must grow: encode a pool per vehicle up front.
    frames: dict[int, list[bytes]] = {}
    for vid in ids:
        v = VehiclePipeline(m, vehicle_id=vid)
        frames[vid] = [
            v.process(inputs, split, precision, seq=q, capture_time=time.time()).frame.data
            for q in range(1, pool + 1)
        ]
        v.close()
    with tempfile.TemporaryDirectory() as tmp:
        port, status = free_port(), free_tcp_port()
        cloud = _cloud(model, port, status, Path(tmp) / "cloud.log")
        eps: dict[int, Any] = {}
        try:
            _wait_ready(f"tcp://127.0.0.1:{status}", cloud)
            eps = {
                vid: open_endpoint("udp://127.0.0.1:0", f"udp://127.0.0.1:{port}") for vid in ids
            }
            frag = {vid: Fragmenter(vid) for vid in ids}
            reasm = {vid: Reassembler() for vid in ids}
            seq = dict.fromkeys(ids, 0)
            sent_at = dict.fromkeys(ids, 0.0)
            done = dict.fromkeys(ids, 0)

            exhausted = False

            def send(vid: int) -> None:
                nonlocal exhausted
                if seq[vid] >= pool:  # the run ends when a vehicle has sent its whole pool
                    exhausted = True
                    return
                seq[vid] += 1
                for d in frag[vid].fragment(frames[vid][seq[vid] - 1], seq[vid]):
                    eps[vid].send(d)
                sent_at[vid] = time.monotonic()

            t_start = time.monotonic()
            for vid in ids:
                send(vid)
            while time.monotonic() - t_start < seconds and not exhausted:
                for vid, ep in eps.items():
                    got = ep.recv(timeout=0.002)
                    while got is not None:
                        for ev in reasm[vid].receive(got[0], time.monotonic()):
                            if isinstance(ev, FrameComplete):
                                r = decode_reply(ev.data)
                                if r.seq == seq[vid]:
                                    done[vid] += int(r.ok)
                                    send(vid)
                        got = ep.recv(timeout=0)
                    if time.monotonic() - sent_at[vid] > 10.0:
                        send(vid)  # no answer: count it lost and go on
            elapsed = time.monotonic() - t_start
        finally:
            for ep in eps.values():
                ep.close()
            _stop(cloud)
    return {
        "benchmark": f"cloud throughput, {model} split={split},{precision}, {vehicles} vehicle(s)",
        "frames_per_s": sum(done.values()) / elapsed,
        "per_vehicle_fps": [round(done[v] / elapsed, 3) for v in ids],
        "seconds": elapsed,
    }


def run(
    json_out: Path | None,
    model: str,
    frames: int,
    seconds: float,
    pool: int,
    period_ms: float,
    vehicle_counts: tuple[int, ...] = VEHICLE_COUNTS,
    send_rates_mbps: tuple[float, ...] = SEND_RATES_MBPS,
    record: str | None = None,
) -> list[dict]:
    """``record``: each overhead run is made twice, without and with ``--record`` (one after the
    other, so both see the same load)."""
    if frames < 2 or pool < 1 or not seconds > 0 or not vehicle_counts:
        raise BenchError("need --frames >= 2 (the first is a warm-up), --pool >= 1, --seconds > 0")
    over = [
        overhead(model, frames, split=2, precision="fp16", period_ms=period_ms,
                 send_rate_mbps=rate, record=rec)
        for rate in send_rates_mbps
        for rec in ((None, record) if record else (None,))
    ]  # fmt: skip
    emit("system overhead per frame (issue 7)", over, None)
    rows = [
        throughput(model, n, seconds, split=2, precision="fp16", pool=pool) for n in vehicle_counts
    ]
    emit("cloud throughput (issue 7)", rows, json_out, extra={"overhead": over})
    return [*over, *rows]
