"""The link shaper's driver as a real process on 127.0.0.1: sockets, clock, status, signals.

The rules (rate, delay, loss, queue, routing, bounds) are tested on the sans-IO relay in
``test_link_relay.py``; these check that the driver wires them to real sockets.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.net.status import request_status
from common.net.transport import BUILD_SCRIPT, free_port, has_zmq_draft, open_endpoint
from link import shaper as shaper_module
from link.settings import LinkSettings
from link.shaper import Shaper

pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
UP_MBPS, DOWN_MBPS = 8.0, 4.0
UP_DELAY_MS, DOWN_DELAY_MS = 20.0, 10.0


def udp_socket(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.bind(("127.0.0.1", port))
    s.settimeout(3.0)
    return s


def recv_n(sock: socket.socket, n: int, size: int) -> tuple[list[bytes], list[float]]:
    data, times = [], []
    try:
        while len(data) < n:
            d, _ = sock.recvfrom(65536)
            data.append(d)
            times.append(time.monotonic())
    except TimeoutError:
        pass
    return data, times


def udp_sockets(pid: int) -> int:
    """UDP sockets process ``pid`` holds: its socket fds whose inodes the kernel lists as UDP (the
    status responder's TCP and ZeroMQ's own descriptors are not counted)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):  # an fd closed while we look
            link = os.readlink(fd)
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    udp = set()
    for table in ("udp", "udp6"):
        path = Path(f"/proc/{pid}/net/{table}")
        if path.exists():
            udp |= {line.split()[9] for line in path.read_text().splitlines()[1:]}
    return len(inodes & udp)


@pytest.fixture
def shaper(tmp_path, request):
    extra = getattr(request, "param", ())  # more flags, by indirect parametrization
    vport, cport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    sport = free_port(socket.SOCK_STREAM)
    cloud = udp_socket(cport)
    summary = tmp_path / "summary.json"
    cmd = [
        sys.executable, "-m", "link", "run", "--insecure",
        "--vehicle-listen", f"udp://127.0.0.1:{vport}",
        "--cloud", f"udp://127.0.0.1:{cport}",
        "--status", f"tcp://127.0.0.1:{sport}",
        "--up-mbps", str(UP_MBPS), "--up-delay-ms", str(UP_DELAY_MS),
        "--down-mbps", str(DOWN_MBPS), "--down-delay-ms", str(DOWN_DELAY_MS),
        "--report-interval", "1", "--summary", str(summary), *extra,
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        status_url = f"tcp://127.0.0.1:{sport}"
        deadline = time.monotonic() + 20.0
        while True:
            try:
                request_status(status_url, timeout_s=0.3)
                break
            except TimeoutError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    _, err = proc.communicate(timeout=5)
                    pytest.fail(f"link shaper did not come up (rc {proc.returncode}):\n{err}")
        yield {
            "proc": proc,
            "vehicle_addr": ("127.0.0.1", vport),
            "cloud": cloud,
            "status": status_url,
            "summary": summary,
        }
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        for stream in (proc.stdout, proc.stderr):
            if stream:
                stream.close()
        cloud.close()


def test_shaper_relays_both_ways_at_rate_and_delay(shaper):
    vehicle = udp_socket()
    cloud = shaper["cloud"]
    try:
        # A single probe: one-way delay is the base delay plus 1 ms of serialisation.
        t0 = time.monotonic()
        vehicle.sendto(b"probe", shaper["vehicle_addr"])
        probe, src = cloud.recvfrom(65536)
        one_way = time.monotonic() - t0
        assert probe == b"probe"
        assert UP_DELAY_MS / 1e3 <= one_way < UP_DELAY_MS / 1e3 + 0.05

        # A burst of 200 x 1000 B through the 8 Mbit/s uplink takes 200 ms to serialise.
        n, size = 200, 1000
        t0 = time.monotonic()
        for i in range(n):
            vehicle.sendto(i.to_bytes(4, "big") * (size // 4), shaper["vehicle_addr"])
        sending = time.monotonic() - t0  # the last datagram queues this much less
        got, times = recv_n(cloud, n, size)
        assert len(got) == n
        assert [int.from_bytes(g[:4], "big") for g in got] == list(range(n))  # order kept
        spread = times[-1] - times[0]
        expected = (n - 1) * size * 8 / (UP_MBPS * 1e6)
        assert expected * 0.85 < spread < expected * 1.25
        assert times[-1] - t0 >= expected + UP_DELAY_MS / 1e3

        # The cloud answers the address the shaper used; replies reach the vehicle at 4 Mbit/s.
        m = 50
        t0 = time.monotonic()
        for _ in range(m):
            cloud.sendto(b"r" * size, src)
        back, btimes = recv_n(vehicle, m, size)
        assert len(back) == m
        down_expected = (m - 1) * size * 8 / (DOWN_MBPS * 1e6)
        assert down_expected * 0.85 < btimes[-1] - btimes[0] < down_expected * 1.25
        assert btimes[0] - t0 >= DOWN_DELAY_MS / 1e3

        st = request_status(shaper["status"], timeout_s=2.0)
        assert st["up"]["forwarded"] == n + 1
        assert st["down"]["forwarded"] == m
        assert st["vehicles"] == 1
    finally:
        vehicle.close()

    proc = shaper["proc"]
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0
    summary = json.loads(shaper["summary"].read_text())
    assert summary == json.loads(out)
    assert summary["up"]["model"]["offered"] == n + 1
    assert summary["up"]["model"]["dropped"]["queue"] == 0
    lat = summary["up"]["added_latency"]
    # The last of the burst waits for the n - 1 before it, less the time the burst took to send.
    assert lat["count"] == n + 1 and lat["max_ms"] >= (expected - sending) * 1e3 - 1.0
    assert summary["up"]["shaper_lateness"]["p95_ms"] < 20.0


def test_replies_reach_the_vehicle_they_answer(shaper):
    """Two vehicles behind one shaper: each gets its own cloud-facing port, like a NAT."""
    cloud = shaper["cloud"]
    cars = [udp_socket(), udp_socket()]
    try:
        seen = {}
        for i, car in enumerate(cars):
            car.sendto(f"car{i}".encode(), shaper["vehicle_addr"])
            data, src = cloud.recvfrom(65536)
            seen[data] = src
        assert seen[b"car0"] != seen[b"car1"]
        for name, src in seen.items():
            cloud.sendto(b"reply-" + name, src)
        for i, car in enumerate(cars):
            data, _ = car.recvfrom(65536)
            assert data == f"reply-car{i}".encode()
        assert request_status(shaper["status"], timeout_s=2.0)["vehicles"] == 2
    finally:
        for car in cars:
            car.close()


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to count sockets")
@pytest.mark.parametrize("shaper", [("--max-peers", "2")], indirect=True)
def test_many_source_ports_open_at_most_max_peers_sockets(shaper):
    """A sender cycling through source ports: the shaper holds two cloud sockets, not fifty, and a
    vehicle that comes after the flood is let in at once (not after --peer-idle-s)."""
    pid = shaper["proc"].pid
    assert udp_sockets(pid) == 1  # the vehicle-facing one
    cloud = shaper["cloud"]
    cars = [udp_socket() for _ in range(50)]
    real = udp_socket()
    try:
        for car in cars:
            car.sendto(b"hello", shaper["vehicle_addr"])
        cloud.settimeout(0.5)
        got, _ = recv_n(cloud, 50, 5)  # waits out the timeout for any beyond two
        # Each newcomer took a side from the least recently active; of the datagrams in flight
        # only the last two still had one when they came due.
        assert len(got) == 2
        st = request_status(shaper["status"], timeout_s=2.0)
        assert st["vehicles"] == 2
        assert st["peer_table"]["evicted"] == 48
        assert st["up"]["driver_dropped"] == {"no_side": 48}
        assert udp_sockets(pid) == 1 + 2
        # The lockout of the issue (finding 4): a new vehicle now is served at once.
        real.sendto(b"real", shaper["vehicle_addr"])
        data, src = cloud.recvfrom(65536)
        assert data == b"real"
        cloud.sendto(b"answer", src)
        real.settimeout(2.0)
        assert real.recvfrom(65536)[0] == b"answer"
        assert udp_sockets(pid) == 1 + 2
    finally:
        for car in [*cars, real]:
            car.close()


def test_hostile_datagrams_do_not_end_the_shaper(shaper):
    """Oversized, empty and junk datagrams from both sides, and datagrams to a cloud-facing port
    from a stranger: the shaper drops what it must, relays the rest, and keeps running."""
    cloud = shaper["cloud"]
    vehicle, stranger = udp_socket(), udp_socket()
    try:
        vehicle.sendto(b"first", shaper["vehicle_addr"])
        data, side_addr = cloud.recvfrom(65536)
        assert data == b"first"
        for junk in (b"", b"\xff" * 9000, os.urandom(60_000), b"\x00" * 8190):
            vehicle.sendto(junk, shaper["vehicle_addr"])
            cloud.sendto(junk, side_addr)
        stranger.sendto(b"forged-reply", side_addr)  # not the cloud: not relayed to the vehicle
        cloud.sendto(b"real-reply", side_addr)
        vehicle.settimeout(1.0)
        down, _ = recv_n(vehicle, 10, 0)
        assert b"forged-reply" not in down and down[-1] == b"real-reply"
        assert sorted(map(len, down)) == [0, 10, 8190]  # the empty and the largest go through
        st = request_status(shaper["status"], timeout_s=2.0)
        assert st["down"]["driver_dropped"] == {"not_from_cloud": 1}
        assert st["vehicle_endpoint"]["received_oversize"] == 2
        assert shaper["proc"].poll() is None
        vehicle.sendto(b"still-here", shaper["vehicle_addr"])
        cloud.settimeout(2.0)
        got = [cloud.recvfrom(65536)[0] for _ in range(3)]
        assert got[-1] == b"still-here"
    finally:
        vehicle.close()
        stranger.close()


def test_shaper_rejects_bad_configuration():
    env = dict(os.environ, PYTHONPATH=str(ROOT), BEVSPLIT_LINK_UP_LOSS="1.5")
    r = subprocess.run(
        [sys.executable, "-m", "link", "run", "--insecure", "--duration", "1"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode != 0
    assert "BEVSPLIT_LINK_UP_LOSS: Input should be less than or equal to 1" in r.stderr


@pytest.mark.skipif(
    not has_zmq_draft(),
    reason=f"pyzmq here has no draft API (zmq.has('draft') is False); build it with {BUILD_SCRIPT}",
)
def test_shaper_over_zmq_udp_both_ways(tmp_path):
    ports = [free_port(socket.SOCK_DGRAM) for _ in range(4)]
    v_listen, v_peer, c_addr, c_listen = (f"zmq+udp://127.0.0.1:{p}" for p in ports)
    vehicle = open_endpoint(local=v_peer, peer=v_listen)
    cloud = open_endpoint(local=c_addr, peer=c_listen)
    sport = free_port(socket.SOCK_STREAM)
    cmd = [
        sys.executable, "-m", "link", "run", "--insecure",
        "--vehicle-listen", v_listen, "--vehicle-peer", v_peer,
        "--cloud", c_addr, "--cloud-listen", c_listen,
        "--status", f"tcp://127.0.0.1:{sport}",
        "--up-mbps", "8", "--down-mbps", "8", "--up-delay-ms", "5", "--down-delay-ms", "5",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20.0
        while True:
            try:
                request_status(f"tcp://127.0.0.1:{sport}", timeout_s=0.3)
                break
            except TimeoutError:
                assert proc.poll() is None and time.monotonic() < deadline, "shaper did not start"
        sent = [bytes([i]) * 1000 for i in range(20)]
        for d in sent:
            assert vehicle.send(d)
        got = [cloud.recv(timeout=3.0) for _ in sent]
        assert [g[0] for g in got if g] == sent
        assert cloud.send(b"cpm-reply")
        back = vehicle.recv(timeout=3.0)
        assert back is not None and back[0] == b"cpm-reply"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate(timeout=5)
        vehicle.close()
        cloud.close()
    assert proc.returncode == 0
    summary = json.loads(out)
    assert summary["up"]["forwarded"] == 20 and summary["down"]["forwarded"] == 1


def test_a_cloud_endpoint_that_cannot_be_opened_does_not_end_the_shaper(monkeypatch):
    """Out of file descriptors (or the cloud's name not resolving) when a vehicle's cloud side
    opens: the shaper logs it once, the relay forgets the side, and the datagram reopens one."""
    vport, cport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    cloud, car = udp_socket(cport), udp_socket()
    settings = LinkSettings(
        insecure=True,
        vehicle_listen=f"udp://127.0.0.1:{vport}",
        cloud=f"udp://127.0.0.1:{cport}",
        up_mbps=100.0,
        down_mbps=100.0,
        up_delay_ms=5.0,
    )
    log = io.StringIO()
    real_open = shaper_module.open_endpoint
    calls = []

    def open_or_fail(local, peer):
        calls.append(peer)
        if len(calls) == 1:
            raise OSError(24, "Too many open files")
        return real_open(local, peer)

    s = Shaper(settings, log=log)
    monkeypatch.setattr(shaper_module, "open_endpoint", open_or_fail)
    try:
        car.sendto(b"first", ("127.0.0.1", vport))
        deadline = time.monotonic() + 3.0
        cloud.settimeout(0.01)
        got = None
        while got is None and time.monotonic() < deadline:
            s.step()
            with contextlib.suppress(TimeoutError):
                got = cloud.recvfrom(65536)[0]
        assert got == b"first"  # the side reopened when the datagram came due
        assert s.open_failures == 1 and len(calls) == 2
        assert log.getvalue().count("cannot open a cloud-facing endpoint") == 1
        assert s.relay.peers.as_dict() == {"opened": 2, "expired": 0, "evicted": 0, "failed": 1}
        assert s.summary()["cloud_endpoint_open_failures"] == 1
    finally:
        s.close()
        cloud.close()
        car.close()
