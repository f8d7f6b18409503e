"""The vehicle node reading nuScenes samples (a generated one-scene dataroot) end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from bevsplit.demo import free_port, free_tcp_port

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live


def test_vehicle_runs_on_nuscenes_samples(tmp_path):
    pytest.importorskip("nuscenes")
    from nuscenes_fixture import make_nuscenes_dataroot

    from common.net.status import request_status

    root = tmp_path / "nus"
    make_nuscenes_dataroot(root, num_samples=3)  # 6 frames loop over its 3 samples twice
    port, status = free_port(), free_tcp_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cloud = subprocess.Popen(
        [sys.executable, "-m", "cloud", "serve", "--listen", f"udp://127.0.0.1:{port}",
         "--status", f"tcp://127.0.0.1:{status}", "--model", "test", "--insecure"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                request_status(f"tcp://127.0.0.1:{status}", timeout_s=0.5)
                break
            except TimeoutError:
                assert cloud.poll() is None and time.monotonic() < deadline
        out = tmp_path / "run"
        r = subprocess.run(
            [sys.executable, "-m", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{port}",
             "--model", "test", "--dataroot", str(root), "--frames", "6", "--period-ms", "300",
             "--lat-max-ms", "1000", "--out", str(out), "--insecure"],
            capture_output=True, text=True, timeout=120, env=env,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
    finally:
        cloud.send_signal(signal.SIGTERM)
        try:
            cloud.wait(15)
        except subprocess.TimeoutExpired:
            cloud.kill()
    lines = [json.loads(x) for x in (out / "telemetry.jsonl").read_text().splitlines()]
    assert len(lines) == 6
    delivered = [x for x in lines if not x["lost"]]
    assert len(delivered) >= 5 and all(x["objects"] is not None for x in delivered)
