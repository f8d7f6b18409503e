"""The live system end to end: cloud, link shaper and vehicle as real processes on 127.0.0.1.

Every test starts its processes through the ``procs`` fixture, which stops them (SIGTERM, then
SIGKILL) whatever happens; every wait is bounded. The ``test`` model keeps compute short.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from common.net.status import request_status
from common.net.transport import BUILD_SCRIPT, free_port, has_zmq_draft, open_endpoint
from common.wire.fragments import Fragmenter, Reassembler
from common.wire.reply import Reply, ReplyStatus, decode_reply

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
A, B = "split=3,fp32", "split=5,fp8"


NO_DRAFT = f"pyzmq here has no draft API (zmq.has('draft') is False); build it with {BUILD_SCRIPT}"
#: The two data planes the three-node tests run on (zmq+udp://, the default, and udp://).
BACKENDS = [
    pytest.param("zmq+udp", marks=pytest.mark.skipif(not has_zmq_draft(), reason=NO_DRAFT)),
    "udp",
]


class Procs:
    """Processes of one test, with their output in files; ``stop_all`` always cleans up."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.running: dict[str, subprocess.Popen] = {}
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        out = (self.folder / f"{name}.out").open("ab")
        err = (self.folder / f"{name}.err").open("ab")
        p = subprocess.Popen(
            [sys.executable, "-m", *args], cwd=ROOT, env=self.env, stdout=out, stderr=err
        )
        self.running[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.err").read_text()[-3000:]

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        p = self.running.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def wait(self, name: str, timeout: float) -> int:
        p = self.running[name]
        try:
            rc = p.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not finish within {timeout} s:\n{self.log(name)}")
        self.running.pop(name)
        return rc

    def stop_all(self) -> None:
        for name in list(self.running):
            self.stop(name, timeout=5.0)


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


def wait_for(pred: Callable[[], object], timeout: float, what: str, procs: Procs | None = None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    logs = "" if procs is None else "\n".join(f"--- {n}\n{procs.log(n)}" for n in procs.running)
    pytest.fail(f"timed out after {timeout} s waiting for {what}\n{logs}")


def status_of(url: str) -> dict | None:
    try:
        return request_status(url, timeout_s=0.3)
    except TimeoutError:
        return None


def telemetry(folder: Path) -> list[dict]:
    path = folder / "telemetry.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(x) for x in lines if x.endswith("}")]


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    return request.param


class System:
    """Ports and command lines of one cloud + link + vehicle set-up over ``scheme``.

    Over zmq+udp:// every reply goes to a configured address (ZeroMQ carries no source address):
    the cloud replies to the link's ``--cloud-listen`` (or, with ``direct``, to the vehicle's
    ``--listen``) and the link's downlink goes to the vehicle's ``--listen``.

    Keys by default, as the nodes: one key file for vehicles 1..9 (``keys``) that all three
    nodes take; ``insecure`` runs them without (``--insecure``)."""

    def __init__(
        self,
        procs: Procs,
        tmp: Path,
        scheme: str = "udp",
        direct: bool = False,
        insecure: bool = False,
        keys: Path | None = None,
    ) -> None:
        from common.wire.auth import generate_keys, write_key_file

        if not insecure and keys is None:
            keys = tmp / "keys.json"
            write_key_file(keys, generate_keys(range(1, 10)), overwrite=True)
        self.keys = keys
        self.key_args = ["--insecure"] if insecure else ["--hmac-keys", str(keys)]
        self.procs = procs
        self.tmp = tmp
        self.scheme = scheme
        self.zmq = scheme == "zmq+udp"
        self.direct = direct
        self.cloud_port = free_port()
        self.link_port = free_port()
        self.vehicle_port = free_port()  # the vehicle's --listen (zmq+udp)
        self.reply_port = free_port()  # the link's --cloud-listen (zmq+udp)
        self.cloud_status = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.link_status = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.cloud_pub = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.out = tmp / "run"

    def url(self, port: int) -> str:
        return f"{self.scheme}://127.0.0.1:{port}"

    def start_cloud(self, *extra: str) -> None:
        reply = []
        if self.zmq:
            reply = ["--reply-to", self.url(self.vehicle_port if self.direct else self.reply_port)]
        self.procs.start(
            "cloud", "cloud", "serve", "--listen", self.url(self.cloud_port), *reply,
            "--model", "test", "--status", self.cloud_status, "--pub", self.cloud_pub,
            *self.key_args, *extra,
        )  # fmt: skip
        wait_for(lambda: status_of(self.cloud_status), 60, "the cloud to serve", self.procs)

    def start_link(self, *extra: str) -> dict:
        peers = []
        if self.zmq:
            peers = ["--vehicle-peer", self.url(self.vehicle_port),
                     "--cloud-listen", self.url(self.reply_port)]  # fmt: skip
        self.procs.start(
            "link", "link", "run", "--vehicle-listen", self.url(self.link_port),
            "--cloud", self.url(self.cloud_port), "--status", self.link_status, *peers,
            *self.key_args, *extra,
        )  # fmt: skip
        return wait_for(lambda: status_of(self.link_status), 30, "the link to run", self.procs)

    def start_vehicle(self, *extra: str, via_link: bool = True, name: str = "vehicle", out=None):
        port = self.link_port if via_link else self.cloud_port
        listen = ["--listen", self.url(self.vehicle_port)] if self.zmq else []
        return self.procs.start(
            name, "vehicle", "run", "--cloud", self.url(port), *listen, "--model", "test",
            "--out", str(out or self.out), *self.key_args, *extra,
        )  # fmt: skip


def test_thirty_frames_delivered_with_cpms_that_decode(procs, tmp_path, backend):
    from common.net.transport import CpmSubscriber
    from common.perception.cpm import decode_cpm

    sysm = System(procs, tmp_path, backend)
    sysm.start_cloud()
    sysm.start_link("--up-mbps", "200", "--up-delay-ms", "2", "--down-delay-ms", "2")
    sub = CpmSubscriber(sysm.cloud_pub, vehicles=[7])
    try:
        sysm.start_vehicle(
            "--vehicle-id", "7", "--mode", "static", "--split", "3", "--precision", "fp16",
            "--period-ms", "100", "--lat-max-ms", "600", "--frames", "34",
        )  # fmt: skip
        assert procs.wait("vehicle", 90) == 0, procs.log("vehicle")
        published = []
        while (got := sub.recv(timeout=0.2)) is not None:
            published.append(got)
    finally:
        sub.close()
    summary = json.loads((sysm.out / "summary.json").read_text())
    rows = telemetry(sysm.out)
    assert summary["frames"] == len(rows) == 34
    good = [r for r in rows if r["cpm_decoded"]]
    assert summary["delivered"] >= 30 and len(good) >= 30, summary
    for r in good:
        assert r["config"] == "split=3,fp16" and r["mode"] == "hybrid"
        assert r["cpm_objects"] == r["objects"] and r["objects"] > 0
        assert r["e2e_ms"] > r["local_ms"] > 0 and r["upload_ms"] >= 0
        for key in ("backbone_ms", "compression_ms", "decompression_ms", "head_ms", "cpm_ms"):
            assert r[key] >= 0
    assert summary["latency_ms"]["p50"] > 0 and summary["selection"] == {"split=3,fp16": 1.0}
    # Other stations get the same CPMs on the cloud's PUB socket, under the vehicle's topic.
    assert published and all(vid == "7" for vid, _ in published)
    assert decode_cpm(published[-1][1]).station.station_id == 7
    st = request_status(sysm.cloud_status)
    assert st["vehicles"]["7"]["processed"] >= 30 and st["drops"] == {}
    # SIGTERM stops the cloud cleanly, with its summary on stdout.
    assert procs.stop("cloud") == 0
    out = (tmp_path / "cloud.out").read_text()
    assert json.loads(out[out.index("{") :])["vehicles"]["7"]["processed"] >= 30


def _write_profile(path: Path) -> None:
    """Two configurations of the test model with switch points far from the trace's rates:
    at lat_max 400 ms A fits above about 5 Mbit/s, B above about 0.6 Mbit/s."""

    def cfg(split, precision, acc, bits):
        return {
            "mode": "hybrid", "split": split, "precision": precision, "accuracy": acc,
            "payload_bits": bits,
            "components": [
                {"name": "backbone", "stage": "local", "mean_ms": 20.0},
                {"name": "head", "stage": "cloud", "mean_ms": 30.0},
                {"name": "c2v", "stage": "downlink", "mean_ms": 5.0},
            ],
        }  # fmt: skip

    path.write_text(
        json.dumps(
            {
                "format": "bevsplit-profile",
                "version": 1,
                "name": "live-test",
                "source": {"kind": "measurement", "description": "test model, rounded"},
                "accuracy_metric": {"name": "proxy:made-up"},
                "configs": [cfg(3, "fp32", 0.5, 1.7e6), cfg(5, "fp8", 0.4, 1.9e5)],
            }
        )
    )


def test_adaptive_vehicle_follows_a_step_down_and_back_up(procs, tmp_path, backend):
    trace = tmp_path / "step.csv"
    # 3 Mbit/s: A does not fit (it needs about 5), B does and its 1.9 Mbit/s at 10 Hz drains the
    # queue the step down left (Equation 4 is per frame; it does not check the sustained rate).
    low_from, low_to, low_mbps = 7.0, 13.0, 3.0
    trace.write_text(
        "time_s,bandwidth_mbps\n"
        + "".join(
            f"{t * 0.5:g},{low_mbps if low_from <= t * 0.5 < low_to else 60}\n" for t in range(60)
        )
    )
    profile = tmp_path / "profile.json"
    _write_profile(profile)
    sysm = System(procs, tmp_path, backend)
    # Frames the cloud gives up incomplete (the drop-tail queue is smaller than an A frame) are
    # reported 0.2 s after their last fragment, with the arrival times of the fragments that came.
    sysm.start_cloud("--frame-timeout", "0.2")
    link = sysm.start_link(
        "--up-trace", str(trace), "--no-loop", "--up-queue-bytes", "250000",
    )  # fmt: skip
    t0 = time.time() - link["uptime_s"]
    sysm.start_vehicle(
        "--profile", str(profile), "--estimator", "last", "--no-correct",
        "--period-ms", "100", "--lat-max-ms", "400", "--fallback-after", "30",
        "--trace", str(trace), "--trace-t0", f"{t0:.6f}", "--no-trace-loop",
    )  # fmt: skip
    # Run until the trace has been back up for 4 s, then stop the vehicle (SIGTERM).
    wait_for(lambda: time.time() > t0 + low_to + 4.0, 60, "the trace to pass")
    assert procs.stop("vehicle") == 0, procs.log("vehicle")
    rows = sorted(telemetry(sysm.out), key=lambda r: r["capture_time"])
    assert rows, procs.log("vehicle")
    at = [(r["capture_time"] - t0, r["config"]) for r in rows]
    runs = [c for i, (_, c) in enumerate(at) if i == 0 or c != at[i - 1][1]]
    assert A in runs and B in runs, runs
    first_b = next(i for i, c in enumerate(runs) if c == B)
    assert A in runs[first_b:], f"never went back up: {runs}"
    # The choice follows the link: B settles within 2.5 s of the step down (the first feedback
    # of the slow link comes when the queue has carried a frame), A within 2 s of the step up.
    low = [c for t, c in at if low_from + 2.5 <= t < low_to]
    high = [c for t, c in at if t >= low_to + 2.0]
    before = [c for t, c in at if t < low_from]
    assert low and low.count(B) / len(low) >= 0.8, at
    assert high and high.count(A) / len(high) >= 0.8, at
    if before:
        assert before.count(A) / len(before) >= 0.8, at
    # The true bandwidth is recorded, and the estimate tracks it in the low segment.
    lows = [r for r in rows if low_from + 2.5 <= r["capture_time"] - t0 < low_to]
    assert all(r["bw_true_mbps"] == pytest.approx(low_mbps) for r in lows)
    est = sorted(r["bw_estimate_mbps"] for r in lows)
    assert 0.5 * low_mbps <= est[len(est) // 2] <= 1.5 * low_mbps, est
    # Once the queue of the step down has drained, B frames are delivered in time again.
    settled = [r for r in lows if r["capture_time"] - t0 >= low_from + 4.0 and r["config"] == B]
    assert settled and sum(not r["violation"] for r in settled) / len(settled) >= 0.5, settled


def test_random_loss_drops_counted_frames_while_the_loop_keeps_its_period(procs, tmp_path, backend):
    sysm = System(procs, tmp_path, backend)
    sysm.start_cloud("--frame-timeout", "0.3")
    sysm.start_link("--up-mbps", "100", "--up-loss", "0.05", "--seed", "3")
    period = 0.1
    sysm.start_vehicle(
        "--mode", "static", "--split", "5", "--precision", "fp16", "--period-ms", "100",
        "--lat-max-ms", "400", "--frames", "40", "--fallback-after", "40",
    )  # fmt: skip
    assert procs.wait("vehicle", 90) == 0, procs.log("vehicle")
    summary = json.loads((sysm.out / "summary.json").read_text())
    rows = sorted(telemetry(sysm.out), key=lambda r: r["capture_time"])
    assert summary["frames"] == len(rows) == 40
    # About 36 datagrams a frame (signed) at 5 % loss: 0.95**36 = 16 % arrive whole, 6 of 40
    # expected (seeded: 4 with keys, the pattern of the loss moved with the tags' bytes).
    assert summary["lost"] >= 3 and summary["delivered"] >= 3, summary
    assert summary["lost"] + summary["delivered"] == 40
    lost = [r for r in rows if r["lost"]]
    assert all(r["violation"] and r["status"] in ("incomplete", "no_reply") for r in lost)
    assert any(r["status"] == "incomplete" for r in lost)  # the cloud said which it gave up
    # The loop kept its period: capture times are 100 ms apart, lost frames or not.
    gaps = [b["capture_time"] - a["capture_time"] for a, b in itertools.pairwise(rows)]
    gaps.sort()
    assert gaps[len(gaps) // 2] == pytest.approx(period, abs=0.01), gaps
    assert summary["node"]["overruns"] <= 4, summary["node"]
    cloud = request_status(sysm.cloud_status)
    assert sum(cloud["vehicles"]["1"]["reassembly"]["lost"].values()) >= 1


def test_vehicle_falls_back_onboard_when_the_cloud_dies_and_returns(procs, tmp_path, backend):
    sysm = System(procs, tmp_path, backend)
    sysm.start_cloud()
    sysm.start_link()
    sysm.start_vehicle(
        "--mode", "static", "--split", "3", "--precision", "fp16", "--period-ms", "100",
        "--lat-max-ms", "300", "--fallback-after", "3", "--duration", "60",
    )  # fmt: skip

    def hybrid_ok(rows):
        return [r for r in rows if r["mode"] == "hybrid" and not r["lost"]]

    wait_for(lambda: len(hybrid_ok(telemetry(sysm.out))) >= 5, 60, "hybrid frames", procs)
    procs.stop("cloud", signal.SIGKILL)
    killed = time.time()
    wait_for(
        lambda: [r for r in telemetry(sysm.out) if r["mode"] == "fallback"], 20, "fallback", procs
    )
    sysm.start_cloud()
    wait_for(
        lambda: [r for r in hybrid_ok(telemetry(sysm.out)) if r["capture_time"] > killed + 1.0],
        30, "hybrid frames after the restart", procs,
    )  # fmt: skip
    assert procs.stop("vehicle") == 0
    rows = sorted(telemetry(sysm.out), key=lambda r: r["capture_time"])
    fb = [r for r in rows if r["mode"] == "fallback"]
    assert fb and all(r["config"] == "onboard" and r["fallback"] for r in fb)
    assert any(r["objects"] for r in fb)  # onboard frames still produce CPMs
    assert all(r["cpm_decoded"] for r in fb if r["cpm_segments"])
    summary = json.loads((sysm.out / "summary.json").read_text())
    assert summary["node"]["fallbacks"] >= 1 and summary["node"]["recoveries"] >= 1
    assert summary["node"]["pongs"] >= 1
    log = (tmp_path / "vehicle.err").read_text()
    assert "falling back to onboard" in log and "back to hybrid" in log
    # In order: hybrid, then fallback, then hybrid again.
    modes = [r["mode"] for r in rows]
    first_fb = modes.index("fallback")
    assert "hybrid" in modes[:first_fb] and "hybrid" in modes[first_fb:]


def _wait_port_free(port: int, timeout: float = 5.0) -> None:
    """A closed ZeroMQ socket frees its UDP port in libzmq's I/O thread, a moment later."""
    end = time.monotonic() + timeout
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
                return
            except OSError:
                if time.monotonic() > end:
                    raise
        time.sleep(0.05)


def test_malformed_and_oversized_datagrams_are_counted_and_others_still_served(
    procs, tmp_path, backend
):
    """Forged datagrams from a plain UDP socket, on either data plane (over zmq+udp:// with
    ZeroMQ's group header, which anyone can write): the cloud counts each and serves a real
    vehicle after them."""
    sysm = System(procs, tmp_path, backend, direct=True, insecure=True)  # unsigned, on purpose
    sysm.start_cloud()
    cloud = ("127.0.0.1", sysm.cloud_port)
    bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bad.settimeout(5.0)
    # Over zmq+udp:// the cloud replies to its --reply-to, where this test listens until the
    # vehicle starts; over udp:// to the address a datagram came from.
    replies = open_endpoint(local=sysm.url(sysm.vehicle_port)) if sysm.zmq else None
    group = b"\x01b" if sysm.zmq else b""  # ZeroMQ's UDP header: the group's length, the group
    try:
        junk = [
            b"",  # empty
            b"BV\x01",  # too short
            b"XX" + bytes(40),  # bad magic
            b"\xab" * 9000,  # oversized (above the 8190-byte datagram limit)
        ]
        frag = Fragmenter(66, 1400).fragment(b"\x00" * 3000, 5)
        junk.append(frag[0][:-10])  # a fragment whose payload is not what its header says
        junk += Fragmenter(66, 1400).fragment(b"NOPE" + bytes(100), 6)  # unknown message
        junk += Fragmenter(66, 1400).fragment(b"BSFR" + bytes(200), 7)  # a frame that is garbage
        # ZeroMQ drops these itself: no header, a header longer than the datagram, another group.
        broken = [b"", b"\xff" + bytes(20), b"\x01c" + b"XX" + bytes(40)] if sysm.zmq else []
        for _ in range(3):
            for d in junk:
                bad.sendto(group + d, cloud)
            for d in broken:
                bad.sendto(d, cloud)
        # The garbage frame gets a reply saying so.
        if replies is not None:
            got = replies.recv(timeout=5.0)
            assert got is not None, "no reply to the garbage frame"
            data = got[0]
            replies.close()
            _wait_port_free(sysm.vehicle_port)
        else:
            data, _ = bad.recvfrom(9000)
        sysm.start_vehicle(
            "--vehicle-id", "2", "--mode", "static", "--split", "5", "--precision", "fp8",
            "--period-ms", "100", "--lat-max-ms", "600", "--frames", "15", via_link=False,
        )  # fmt: skip
        assert procs.wait("vehicle", 90) == 0, procs.log("vehicle")
    finally:
        bad.close()
        if replies is not None:
            replies.close()
    summary = json.loads((sysm.out / "summary.json").read_text())
    assert summary["delivered"] >= 12, summary
    st = request_status(sysm.cloud_status)
    drops = st["drops"]
    assert drops["datagram:too_short"] >= 6  # the empty and the 3-byte datagrams
    # libzmq reads at most 8192 bytes of a datagram: over zmq+udp:// the oversized one arrives
    # cut to 8190 bytes and fails on its magic instead.
    assert drops["datagram:bad_magic"] == (6 if sysm.zmq else 3), drops
    assert st["endpoint"]["received_oversize"] == (0 if sysm.zmq else 3)
    assert drops["datagram:length_mismatch"] == 3
    assert drops["message:unknown"] == 1  # later copies are duplicates of a closed message
    assert sum(n for k, n in drops.items() if k.startswith("frame:")) == 1, drops
    assert st["vehicles"]["66"]["processed"] == 0 and st["vehicles"]["2"]["processed"] >= 12
    assert st["reassembly_drops"].get("late", 0) >= 2  # the repeated complete messages
    (ev,) = Reassembler().receive(data, 0.0)
    reply = decode_reply(ev.data)
    assert isinstance(reply, Reply) and (reply.vehicle_id, reply.seq) == (66, 7)
    assert reply.status == ReplyStatus.BAD_FRAME and reply.error and not reply.cpm


def test_emulated_engine_runs_the_three_nodes_at_the_papers_period(procs, tmp_path):
    from common.adaptation.profile import load_profile
    from common.compute.emulated import frame_wire_bytes
    from common.wire.auth import generate_keys, write_key_file

    keys = tmp_path / "keys.json"
    write_key_file(keys, generate_keys([3]))
    emulated = ("--engine", "emulated", "--profile", "paper")
    sysm = System(procs, tmp_path, keys=keys)
    sysm.start_cloud(*emulated)
    sysm.start_link("--up-mbps", "200", "--up-delay-ms", "2", "--down-delay-ms", "2")
    sysm.start_vehicle(
        *emulated, "--vehicle-id", "3", "--mode", "static", "--split", "2", "--precision",
        "fp16", "--period-ms", "100", "--lat-max-ms", "100", "--frames", "30",
    )  # fmt: skip
    assert procs.wait("vehicle", 60) == 0, procs.log("vehicle")
    summary = json.loads((sysm.out / "summary.json").read_text())
    rows = telemetry(sysm.out)
    assert summary["frames"] == len(rows) == 30 and summary["delivered"] >= 28, summary
    assert summary["engine"] == "emulated" and summary["engine_config"]["profile"] == "paper"
    p = load_profile("paper")
    c = next(x for x in p.configs if str(x.key) == "split=2,fp16")
    want_bytes = c.payload_bits / 8
    for r in rows:
        assert r["engine"] == "emulated" and r["config"] == "split=2,fp16"
        assert abs(frame_wire_bytes(p, r["bytes"]) - want_bytes) <= 12
        assert set(k for k in r if k.endswith("_ms") and r[k] is not None) >= {
            "backbone_ms", "compression_ms", "local_ms"
        }  # fmt: skip
    done = [r for r in rows if not r["lost"]]
    # The drawn stage times, and the vehicle waits them out: the e2e covers local + cloud.
    local = sum(r["local_ms"] for r in done) / len(done)
    cloud = sum(r["cloud_ms"] for r in done) / len(done)
    assert local == pytest.approx(c.local_ms, rel=0.15) and cloud == pytest.approx(
        c.cloud_ms, rel=0.15
    )
    assert all(r["e2e_ms"] >= r["local_ms"] + r["cloud_ms"] for r in done)
    assert all(r["cpm_decoded"] and r["cpm_objects"] == r["objects"] > 0 for r in done)
    st = request_status(sysm.cloud_status)
    assert st["engine"] == "emulated" and st["drops"] == {}
    assert st["vehicles"]["3"]["processed"] >= 28
