"""Issue #25's attacks, live on 127.0.0.1: each measured as the legitimate vehicle's delivered
fraction (``delivered / frames`` of its summary), with real cloud, link and vehicle processes.

1. 1-byte datagrams at 4,000/s from 128 rotating source ports to the link's vehicle port, keys
   on (the link's NAT table used to evict the vehicle: 1.00 -> 0.00).
2. An on-path copier re-sends the vehicle's signed datagrams to the cloud from another address,
   ahead of the link (and to the link from a third), udp (the cloud used to reply to it).
3. A fresh-id flood at 2,000 datagrams/s, no keys (``--insecure``), the vehicle's frames spread
   over time by the link (a vehicle mid-frame used to be evicted: 0.00).
4. Old captured frames replayed in ascending order after a cloud restart (used to be processed).
5. Forged replies and junk on future sequence numbers to the vehicle over zmq+udp (keys on by
   default; and ``--insecure``, where junk no longer pre-closes the next sequence numbers).
6. Junk to the link's cloud-facing zmq+udp port (used to be relayed down to the vehicle).
7. The key given as ``BEVSPLIT_VEHICLE_HMAC_KEY``: no key material in any run file or log.

Every process is stopped at the end; every run is bounded (a few seconds of frames).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.net.status import request_status
from common.net.transport import free_port as transport_free_port
from common.net.transport import has_zmq_draft
from common.wire.auth import fingerprint, generate_keys, write_key_file
from common.wire.fragments import Fragmenter
from common.wire.reply import Arrival, Reply, encode_reply

pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
VID = 1
FRAMES = 24
VEHICLE = ["--model", "test", "--vehicle-id", str(VID), "--mode", "static", "--split", "5",
           "--precision", "fp8", "--period-ms", "150", "--lat-max-ms", "800"]  # fmt: skip
needs_zmq = pytest.mark.skipif(not has_zmq_draft(), reason="pyzmq without the draft API")
RESULTS: dict[str, float] = {}  # row -> delivered fraction, printed at the end


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    return transport_free_port(kind)


class Nodes:
    """The processes of one test, stopped at the end whatever happens."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, env: dict[str, str] | None = None) -> None:
        full = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), **(env or {})}
        log = (self.tmp / f"{name}.log").open("ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", *args], cwd=ROOT, env=full, stdout=log, stderr=log
        )

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-3000:]

    def wait_status(self, name: str, url: str, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return request_status(url, timeout_s=0.5)
            except TimeoutError:
                assert self.procs[name].poll() is None, self.log(name)
                assert time.monotonic() < deadline, f"{name} never answered"

    def wait(self, name: str, timeout: float = 90.0) -> int:
        return self.procs[name].wait(timeout)

    def stop(self, name: str) -> None:
        p = self.procs.pop(name, None)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)


@pytest.fixture
def nodes(tmp_path):
    n = Nodes(tmp_path)
    yield n
    n.stop_all()


@pytest.fixture
def keys(tmp_path) -> Path:
    path = tmp_path / "keys.json"
    write_key_file(path, generate_keys([VID]))
    return path


def delivered(run: Path, row: str) -> tuple[float, dict]:
    summary = json.loads((run / "summary.json").read_text())
    fraction = summary["delivered"] / summary["frames"]
    RESULTS[row] = fraction
    print(f"row {row}: delivered {summary['delivered']}/{summary['frames']} = {fraction:.2f}")
    return fraction, summary


class Flood(threading.Thread):
    """Sends ``make(i)`` to ``dest`` at ``rate`` datagrams/s from ``ports`` rotating sockets."""

    def __init__(self, dest, make, rate: float, ports: int = 1) -> None:
        super().__init__(daemon=True)
        self.dest, self.make, self.rate = dest, make, rate
        self.socks = []
        for _ in range(ports):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            self.socks.append(s)
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            due = int((time.monotonic() - t0) * self.rate)
            while self.sent < due:
                with contextlib.suppress(OSError):
                    self.socks[self.sent % len(self.socks)].sendto(self.make(self.sent), self.dest)
                self.sent += 1
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        for s in self.socks:
            s.close()


def _cloud(nodes: Nodes, port: int, status: str, *extra: str) -> None:
    nodes.start("cloud", "cloud", "serve", "--listen", f"udp://127.0.0.1:{port}", "--model",
                "test", "--status", status, *extra)  # fmt: skip
    nodes.wait_status("cloud", status)


def _link(nodes: Nodes, vport: int, cport: int, status: str, *extra: str) -> dict:
    nodes.start("link", "link", "run", "--vehicle-listen", f"udp://127.0.0.1:{vport}",
                "--cloud", f"udp://127.0.0.1:{cport}", "--status", status,
                *(extra if "--up-mbps" in extra else ("--up-mbps", "100", *extra)))  # fmt: skip
    return nodes.wait_status("link", status, 30)


def test_row1_a_flood_from_128_source_ports_does_not_evict_a_keyed_vehicle(nodes, keys, tmp_path):
    cport, lport = free_port(), free_port()
    cst, lst = (f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    _cloud(nodes, cport, cst, "--hmac-keys", str(keys))
    _link(nodes, lport, cport, lst, "--hmac-keys", str(keys), "--max-peers", "64")
    flood = Flood(("127.0.0.1", lport), lambda i: b"x", rate=4000, ports=128)
    flood.start()
    try:
        nodes.start("vehicle", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{lport}",
                    "--hmac-keys", str(keys), "--frames", str(FRAMES), "--out",
                    str(tmp_path / "run"), *VEHICLE)  # fmt: skip
        assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
        link = request_status(lst, timeout_s=2.0)
    finally:
        flood.close()
    fraction, _ = delivered(tmp_path / "run", "1")
    assert fraction >= 0.95
    assert link["peer_table"]["evicted"] == 0 and link["vehicles"] == 1
    assert link["up"]["driver_dropped"]["malformed"] > 0.5 * flood.sent > 10_000


class Copier(threading.Thread):
    """On the vehicle's path to the link: forwards both ways, and re-sends every datagram of
    the vehicle to the cloud from another address first (ahead of the link), and to the link
    from a third. Whatever comes back to its other addresses is stolen."""

    def __init__(self, link: tuple[str, int], cloud: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.link, self.cloud = link, cloud
        self.path = self._sock(0.02)
        self.to_cloud, self.to_link = self._sock(0), self._sock(0)
        self.vehicle: tuple[str, int] | None = None
        self.copies = 0
        self.stop = threading.Event()

    @staticmethod
    def _sock(timeout: float) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(timeout) if timeout else s.setblocking(False)
        return s

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, src = self.path.recvfrom(9000)
            except TimeoutError:
                continue
            if src == self.link:
                if self.vehicle is not None:
                    self.path.sendto(data, self.vehicle)
                continue
            self.vehicle = src
            self.to_cloud.sendto(data, self.cloud)  # the copy, ahead of the original
            self.path.sendto(data, self.link)
            self.to_link.sendto(data, self.link)
            self.copies += 2

    def stolen(self) -> int:
        n = 0
        for s in (self.to_cloud, self.to_link):
            while True:
                try:
                    s.recvfrom(9000)
                except BlockingIOError:
                    break
                n += 1
        return n


def test_row2_an_on_path_copier_ahead_of_the_link_gains_nothing(nodes, keys, tmp_path):
    cport, lport = free_port(), free_port()
    cst, lst = (f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    _cloud(nodes, cport, cst, "--hmac-keys", str(keys))
    # 20 ms of uplink delay: the copies reach the cloud well before the originals.
    _link(nodes, lport, cport, lst, "--hmac-keys", str(keys), "--up-delay-ms", "20")
    copier = Copier(("127.0.0.1", lport), ("127.0.0.1", cport))
    copier.start()
    try:
        port = copier.path.getsockname()[1]
        nodes.start("vehicle", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{port}",
                    "--hmac-keys", str(keys), "--frames", str(FRAMES), "--out",
                    str(tmp_path / "run"), *VEHICLE)  # fmt: skip
        # The vehicle takes replies only from its peer (the copier's path socket, which
        # forwards what the link sends back).
        assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
        stolen = copier.stolen()
        cloud = request_status(cst, timeout_s=2.0)
        link = request_status(lst, timeout_s=2.0)
    finally:
        copier.stop.set()
        copier.join(5)
    fraction, _ = delivered(tmp_path / "run", "2")
    print(f"row 2: {copier.copies} copies sent, {stolen} datagrams came back to the copier")
    assert fraction >= 0.95
    assert copier.copies >= 2 * FRAMES
    assert link["up"]["driver_dropped"].get("not_bound", 0) > 0  # the copies to the link
    assert cloud["drops"].get("replay:closed", 0) > 0  # the originals after the copies
    assert stolen <= 2  # at most the first message's reply, before the link's datagrams came


@pytest.mark.parametrize(("rate", "ports"), [(100, 16), (2000, 16), (2000, 128)])
def test_row3_a_fresh_id_flood_without_keys_never_evicts_a_vehicle_mid_frame(
    nodes, tmp_path, rate, ports
):
    cport, lport = free_port(), free_port()
    cst, lst = (f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    _cloud(nodes, cport, cst, "--insecure")
    _link(nodes, lport, cport, lst, "--insecure", "--up-mbps", "5")  # frames take ms to pass

    def fresh(i: int) -> bytes:  # the first fragment of a 3-fragment frame of a new vehicle id
        return Fragmenter(10_000 + i, 1400).fragment(bytes(3000), 1)[0]

    flood = Flood(("127.0.0.1", cport), fresh, rate=rate, ports=ports)
    flood.start()
    try:
        # A paced frame: its datagrams leave in several bursts while the flood runs.
        nodes.start("vehicle", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{lport}",
                    "--insecure", "--frames", str(FRAMES), "--send-rate-mbps", "2",
                    "--out", str(tmp_path / "run"), *VEHICLE[:-2], "--lat-max-ms",
                    "1500")  # fmt: skip
        assert nodes.wait("vehicle", 120) == 0, nodes.log("vehicle")
        cloud = request_status(cst, timeout_s=2.0)
    finally:
        flood.close()
    fraction, summary = delivered(tmp_path / "run", f"3 ({rate}/s, {ports} ports)")
    print(f"row 3: {flood.sent} fresh ids sent, cloud drops {cloud['drops']}")
    assert fraction >= 0.95
    if ports == 16 and rate == 2000:  # 16 sources: a burst of 4 each, then 2 a second
        assert cloud["drops"].get("newcomer:rate", 0) > 0.5 * flood.sent
    assert summary["frames"] == FRAMES


class Recorder(threading.Thread):
    """Forwards one vehicle's datagrams to the cloud and back, and keeps a copy of them."""

    def __init__(self, cloud: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.cloud, self.vehicle = cloud, None
        self.captured: list[bytes] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, src = self.sock.recvfrom(9000)
            except TimeoutError:
                continue
            if src == self.cloud:
                if self.vehicle is not None:
                    self.sock.sendto(data, self.vehicle)
            else:
                self.vehicle = src
                self.captured.append(data)
                self.sock.sendto(data, self.cloud)


def test_row4_old_frames_replayed_after_a_cloud_restart_are_refused(nodes, keys, tmp_path):
    cport = free_port()
    cst = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    cloud_args = ("--hmac-keys", str(keys))
    _cloud(nodes, cport, cst, *cloud_args)
    rec = Recorder(("127.0.0.1", cport))
    rec.start()
    try:
        nodes.start("vehicle", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{rec.sock.getsockname()[1]}",
                    "--hmac-keys", str(keys), "--frames", "8", "--out",
                    str(tmp_path / "run"), *VEHICLE)  # fmt: skip
        assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
    finally:
        rec.stop.set()
        rec.join(5)
    fraction, _ = delivered(tmp_path / "run", "4 (before the restart)")
    assert fraction >= 0.85
    nodes.stop("cloud")
    assert (tmp_path / "keys.json.replay").is_file()  # the marks, persisted beside the keys
    _cloud(nodes, cport, cst, *cloud_args)  # restarted, the same command line
    by_seq: dict[int, list[bytes]] = {}
    for d in rec.captured:
        by_seq.setdefault(int.from_bytes(d[8:16], "big"), []).append(d)
    old = [by_seq[s] for s in sorted(by_seq)[:5]]  # five old frames, in ascending order
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for frame in old:
            for d in frame:
                evil.sendto(d, ("127.0.0.1", cport))
            time.sleep(0.05)
        time.sleep(1.0)
        st = request_status(cst, timeout_s=2.0)
    finally:
        evil.close()
    replays = st["drops"].get("replay:closed", 0) + st["drops"].get("replay:old", 0)
    print(f"row 4: {len(old)} old frames replayed after the restart, processed {st['processed']}")
    assert st["processed"] == 0 and replays == sum(len(f) for f in old)


def _latest_seq(run: Path, nodes: Nodes, timeout: float = 60.0) -> int:
    """The sequence number of the vehicle's latest frame in its telemetry (waits for one)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        path = run / "telemetry.jsonl"
        lines = path.read_text().splitlines() if path.is_file() else []
        if lines and lines[-1].endswith("}"):
            return int(json.loads(lines[-1])["seq"])
        assert nodes.procs["vehicle"].poll() is None, nodes.log("vehicle")
        time.sleep(0.05)
    raise AssertionError("the vehicle wrote no telemetry")


def _zmq_frame(data: bytes) -> bytes:
    return b"\x01b" + data  # ZeroMQ's UDP framing: the group's length and the group ("b")


@needs_zmq
@pytest.mark.parametrize("mode", ["keys", "insecure"])
def test_row5_forged_replies_and_junk_over_zmq_change_nothing(nodes, keys, tmp_path, mode):
    cport, vport, cst = free_port(), free_port(), f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    key_args = ["--hmac-keys", str(keys)] if mode == "keys" else ["--insecure"]
    nodes.start("cloud", "cloud", "serve", "--listen", f"zmq+udp://127.0.0.1:{cport}",
                "--reply-to", f"zmq+udp://127.0.0.1:{vport}", "--model", "test", "--status",
                cst, *key_args)  # fmt: skip
    nodes.wait_status("cloud", cst)
    t0 = time.time()
    nodes.start("vehicle", "vehicle", "run", "--cloud", f"zmq+udp://127.0.0.1:{cport}",
                "--listen", f"zmq+udp://127.0.0.1:{vport}", *key_args, "--frames", str(FRAMES),
                "--out", str(tmp_path / "run"), *VEHICLE)  # fmt: skip
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", vport)
    forged = 0
    try:
        last = _latest_seq(tmp_path / "run", nodes)
        # 300 junk datagrams on the next 300 sequence numbers (first fragments of 2): they used
        # to close them in the vehicle's reassembler, so 0/90 hybrid for 18 s.
        for k in range(1, 301):
            evil.sendto(_zmq_frame(Fragmenter(VID, 1400).fragment(bytes(2000), last + k)[0]), dest)
        while nodes.procs["vehicle"].poll() is None and time.time() - t0 < 90:
            if mode == "keys":  # forged replies: 777 objects and a 1 Gbit/s sample
                last = _latest_seq(tmp_path / "run", nodes)
                for guess in range(last + 1, last + 4):
                    lie = Reply("frame", VID, guess, objects=777, sent=time.time(),
                                arrival=Arrival(0.0, 1e-5, 1250, 2))  # fmt: skip
                    for d in Fragmenter(VID, 1400).fragment(encode_reply(lie), guess):
                        evil.sendto(_zmq_frame(d), dest)
                        forged += 1
            time.sleep(0.02)
        assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
    finally:
        evil.close()
    fraction, summary = delivered(tmp_path / "run", f"5 ({mode})")
    rows = [
        json.loads(x) for x in (tmp_path / "run" / "telemetry.jsonl").read_text().split("\n") if x
    ]
    assert fraction >= 0.95
    assert all(r["objects"] != 777 for r in rows)
    if mode == "keys":
        print(f"row 5 (keys): {forged} forged reply datagrams sent")
        assert summary["node"]["bad_replies"].get("auth:no_tag", 0) > 0


@needs_zmq
def test_row6_junk_to_the_links_cloud_side_is_not_relayed_down(nodes, keys, tmp_path):
    cport, lport, vport, rport = (free_port() for _ in range(4))
    cst, lst = (f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    nodes.start("cloud", "cloud", "serve", "--listen", f"zmq+udp://127.0.0.1:{cport}",
                "--reply-to", f"zmq+udp://127.0.0.1:{rport}", "--model", "test", "--status",
                cst, "--hmac-keys", str(keys))  # fmt: skip
    nodes.wait_status("cloud", cst)
    nodes.start("link", "link", "run", "--vehicle-listen", f"zmq+udp://127.0.0.1:{lport}",
                "--vehicle-peer", f"zmq+udp://127.0.0.1:{vport}", "--cloud",
                f"zmq+udp://127.0.0.1:{cport}", "--cloud-listen", f"zmq+udp://127.0.0.1:{rport}",
                "--status", lst, "--hmac-keys", str(keys), "--up-mbps", "100", "--down-mbps",
                "100")  # fmt: skip
    nodes.wait_status("link", lst, 30)
    # 2,000 datagrams/s of 1,400 bytes: 22 Mbit/s of junk to the link's cloud-facing port.
    flood = Flood(("127.0.0.1", rport), lambda i: _zmq_frame(bytes([i % 256]) * 1398), rate=2000)
    flood.start()
    try:
        nodes.start("vehicle", "vehicle", "run", "--cloud", f"zmq+udp://127.0.0.1:{lport}",
                    "--listen", f"zmq+udp://127.0.0.1:{vport}", "--hmac-keys", str(keys),
                    "--frames", str(FRAMES), "--out", str(tmp_path / "run"), *VEHICLE)  # fmt: skip
        assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
        link = request_status(lst, timeout_s=2.0)
    finally:
        flood.close()
    fraction, summary = delivered(tmp_path / "run", "6")
    relayed_junk = sum(n for k, n in summary["node"]["bad_replies"].items() if "datagram" in k)
    print(f"row 6: {flood.sent} junk datagrams, link dropped {link['down']['driver_dropped']}")
    assert fraction >= 0.95
    assert relayed_junk == 0 and link["down"]["driver_dropped"]["malformed"] > 0.5 * flood.sent


def test_row7_no_key_material_in_run_files_logs_or_the_process_list(nodes, keys, tmp_path):
    cport = free_port()
    cst, vst = (f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    psk = json.loads(keys.read_text())[str(VID)]
    _cloud(nodes, cport, cst, "--hmac-keys", str(keys), "--summary", str(tmp_path / "cloud.json"))
    nodes.start("vehicle", "vehicle", "run", "--cloud", f"udp://127.0.0.1:{cport}",
                "--frames", "16", "--status", vst, "--out", str(tmp_path / "run"), *VEHICLE,
                env={"BEVSPLIT_VEHICLE_HMAC_KEY": psk})  # fmt: skip
    st = nodes.wait_status("vehicle", vst, 60)
    cmdline = Path(f"/proc/{nodes.procs['vehicle'].pid}/cmdline").read_bytes().decode()
    assert nodes.wait("vehicle") == 0, nodes.log("vehicle")
    nodes.stop("cloud")
    from typer.testing import CliRunner

    from bevsplit.cli import app

    report = CliRunner().invoke(app, ["report", str(tmp_path / "run")])
    assert report.exit_code == 0, report.output
    fraction, summary = delivered(tmp_path / "run", "7")
    assert fraction >= 0.85
    assert summary["settings"]["hmac_key"] == f"sha256:{fingerprint(bytes.fromhex(psk))}"
    texts = {p.name: p.read_text(errors="replace") for p in (tmp_path / "run").iterdir()
             if p.suffix in (".json", ".jsonl", ".log")}  # fmt: skip
    texts.update(cmdline=cmdline, status=json.dumps(st), vehicle_log=nodes.log("vehicle"))
    texts["cloud.json"] = (tmp_path / "cloud.json").read_text()
    assert "report.json" in texts and "summary.json" in texts
    for name, text in texts.items():
        assert psk not in text and psk.upper() not in text, name


def test_zz_print_the_measured_fractions():
    """Not a check: the fractions measured above, in one place (``pytest -s`` shows them)."""
    for row, fraction in sorted(RESULTS.items()):
        print(f"issue #25 row {row}: delivered fraction {fraction:.2f}")
