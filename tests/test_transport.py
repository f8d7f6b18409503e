"""Datagram endpoints (plain UDP, ZeroMQ RADIO/DISH over UDP), status REQ/REP and CPM PUB/SUB."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.net import transport
from common.net.status import StatusResponder, request_status
from common.net.transport import (
    BUILD_SCRIPT,
    FREE_PORT_RANGE,
    MAX_DATAGRAM_BYTES,
    PROBE_MAGIC,
    CpmPublisher,
    CpmSubscriber,
    DatagramTooLarge,
    DraftUnavailable,
    TransportError,
    UdpEndpoint,
    free_port,
    has_zmq_draft,
    open_endpoint,
    parse_url,
    wait_readable,
)

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@pytest.fixture
def udp_pair():
    a = open_endpoint(local="udp://127.0.0.1:0")
    b = open_endpoint(peer=a.local_url)
    yield a, b
    a.close()
    b.close()


def test_parse_url():
    u = parse_url("udp://127.0.0.1:5000")
    assert (u.scheme, u.host, u.port) == ("udp", "127.0.0.1", 5000)
    assert parse_url("zmq+udp://*:7000").host == "0.0.0.0"
    for bad in ("tcp://127.0.0.1:5000", "udp://127.0.0.1", "udp://:5000", "udp://h:99999", "x"):
        with pytest.raises(TransportError, match="bad endpoint URL"):
            parse_url(bad)


def test_udp_round_trip(udp_pair):
    a, b = udp_pair
    assert isinstance(a, UdpEndpoint)
    payload = bytes(range(256)) * 4
    assert b.send(payload)
    got = a.recv(timeout=2.0)
    assert got is not None
    data, src = got
    assert data == payload
    assert src[1] == b.local_address[1]
    assert a.send(b"reply", src)
    back = b.recv(timeout=2.0)
    assert back is not None and back[0] == b"reply"
    assert a.counters.received == 1 and b.counters.sent_bytes == len(payload)
    # The largest datagram of the wire format travels whole.
    big = b"\xab" * MAX_DATAGRAM_BYTES
    assert b.send(big)
    got = a.recv(timeout=2.0)
    assert got is not None and got[0] == big


def test_oversized_datagram_rejected_clearly(udp_pair):
    a, b = udp_pair
    with pytest.raises(
        DatagramTooLarge, match=rf"{MAX_DATAGRAM_BYTES + 1} bytes.*{MAX_DATAGRAM_BYTES}"
    ):
        b.send(b"x" * (MAX_DATAGRAM_BYTES + 1))
    with pytest.raises(TypeError):
        b.send("text")  # type: ignore[arg-type]
    # From the network an oversized datagram is counted and dropped, never returned.
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw.sendto(b"y" * 9000, a.local_address)
        raw.sendto(b"ok", a.local_address)
    finally:
        raw.close()
    got = a.recv(timeout=2.0)
    assert got is not None and got[0] == b"ok"
    assert a.counters.received_oversize == 1


def test_recv_timeout_and_no_destination(udp_pair):
    a, _ = udp_pair
    assert a.recv(timeout=0) is None
    t0 = time.monotonic()
    assert a.recv(timeout=0.2) is None
    waited = time.monotonic() - t0
    assert 0.15 <= waited < 1.0
    with pytest.raises(TransportError, match="no destination"):
        a.send(b"nowhere")


def test_wait_readable_picks_the_ready_endpoint(udp_pair):
    a, b = udp_pair
    c = open_endpoint(local="udp://127.0.0.1:0")
    try:
        assert wait_readable([a, c], 0.05) == []
        b.send(b"ping")
        assert wait_readable([a, c], 2.0) == [0]
    finally:
        c.close()


def test_send_to_dead_port_does_not_raise():
    port = free_udp_port()
    ep = open_endpoint(peer=f"udp://127.0.0.1:{port}")
    try:
        for _ in range(3):
            ep.send(b"into the void")  # True or False (ICMP), never an exception
        assert ep.recv(timeout=0.05) is None
    finally:
        ep.close()


def test_mixed_schemes_rejected():
    with pytest.raises(TransportError, match="different transports"):
        open_endpoint(local="udp://127.0.0.1:0", peer="zmq+udp://127.0.0.1:5000")


# -- ZeroMQ over UDP (RADIO/DISH; needs the draft API) -----------------------------------------------

needs_draft = pytest.mark.skipif(
    not has_zmq_draft(),
    reason=f"pyzmq here has no draft API (zmq.has('draft') is False); build it with {BUILD_SCRIPT}",
)


def test_zmq_udp_without_draft_falls_back_to_udp_and_says_so_once(monkeypatch, capsys):
    """No draft API: ZmqUdpEndpoint names the build script; open_endpoint (what the nodes use)
    opens plain UDP on the same addresses and says so in one line, once per process."""
    monkeypatch.setattr(transport, "has_zmq_draft", lambda: False)
    monkeypatch.setattr(transport, "_fallback_said", False)
    with pytest.raises(DraftUnavailable, match=r"build-zmq-draft\.sh"):
        transport.ZmqUdpEndpoint(local=parse_url("zmq+udp://127.0.0.1:5000"))
    pa, pb = free_udp_port(), free_udp_port()
    a = open_endpoint(local=f"zmq+udp://127.0.0.1:{pa}", peer=f"zmq+udp://127.0.0.1:{pb}")
    b = open_endpoint(local=f"zmq+udp://127.0.0.1:{pb}", peer=f"zmq+udp://127.0.0.1:{pa}")
    try:
        assert isinstance(a, UdpEndpoint) and a.local_url == f"udp://127.0.0.1:{pa}"
        assert a.send(b"ping")
        got = b.recv(timeout=2.0)
        assert got is not None and got[0] == b"ping"
        assert b.send(b"pong")  # to its configured peer, as over zmq+udp
        back = a.recv(timeout=2.0)
        assert back is not None and back[0] == b"pong"
    finally:
        a.close()
        b.close()
    err = capsys.readouterr().err
    assert err.count("falling back") + err.count("using plain udp://") == 1
    assert err.strip().count("\n") == 0


@needs_draft
def test_zmq_udp_round_trip_both_ways():
    pa, pb = free_udp_port(), free_udp_port()
    a = open_endpoint(local=f"zmq+udp://127.0.0.1:{pa}", peer=f"zmq+udp://127.0.0.1:{pb}")
    b = open_endpoint(local=f"zmq+udp://127.0.0.1:{pb}", peer=f"zmq+udp://127.0.0.1:{pa}")
    try:  # no wait: the DISHes are bound when opened, the RADIOs queue until their socket opens
        big = bytes(range(256)) * 31 + b"\x01" * (MAX_DATAGRAM_BYTES - 256 * 31)
        assert a.send(b"hello") and a.send(big)
        got = [b.recv(timeout=2.0), b.recv(timeout=2.0)]
        assert [g[0] for g in got if g] == [b"hello", big]  # the 8190-byte one arrives whole
        assert b.send(b"back")
        assert wait_readable([a], 2.0) == [0]
        back = a.recv(timeout=0)
        assert back is not None and back[0] == b"back"
        with pytest.raises(DatagramTooLarge):
            a.send(b"z" * (MAX_DATAGRAM_BYTES + 1))
        t0 = time.monotonic()
        assert a.recv(timeout=0.2) is None
        assert 0.15 <= time.monotonic() - t0 < 1.0
    finally:
        a.close()
        b.close()


def test_free_port_is_outside_the_ephemeral_range_and_bindable():
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        port = free_port(kind)
        assert FREE_PORT_RANGE[0] <= port <= FREE_PORT_RANGE[1]
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))


@needs_draft
def test_zmq_udp_refuses_a_port_another_socket_holds():
    """libzmq would bind in its I/O thread, fail out of sight and leave a DISH that never receives;
    the endpoint says so when it opens instead."""
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", 0))
    port = squatter.getsockname()[1]
    try:
        with pytest.raises(TransportError, match=f"cannot bind zmq\\+udp endpoint .*:{port}"):
            open_endpoint(local=f"zmq+udp://127.0.0.1:{port}")
    finally:
        squatter.close()


@needs_draft
def test_zmq_udp_second_dish_on_one_port_is_refused():
    """With SO_REUSEADDR (set by libzmq) a second DISH could share the port and take datagrams."""
    url = f"zmq+udp://127.0.0.1:{free_udp_port()}"
    first = open_endpoint(local=url)
    try:
        with pytest.raises(TransportError, match="cannot bind"):
            open_endpoint(local=url)
        tx = open_endpoint(peer=url)
        try:
            assert tx.send(b"still-mine")
            got = first.recv(timeout=2.0)
            assert got is not None and got[0] == b"still-mine"
        finally:
            tx.close()
    finally:
        first.close()


@needs_draft
def test_zmq_udp_dish_that_gets_no_probe_raises(monkeypatch):
    """The port taken between the check and libzmq's bind: the probes reach the other socket, and
    the endpoint raises rather than open a DISH that receives nothing."""
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", 0))
    squatter.settimeout(1.0)
    port = squatter.getsockname()[1]
    monkeypatch.setattr(transport, "_check_port_free", lambda addr, url: None)
    try:
        t0 = time.monotonic()
        with pytest.raises(TransportError, match=r"received none of its own probes within 0\.3 s"):
            transport.ZmqUdpEndpoint(local=parse_url(f"zmq+udp://127.0.0.1:{port}"),
                                     ready_timeout_s=0.3)  # fmt: skip
        assert time.monotonic() - t0 < 2.0
        data, _ = squatter.recvfrom(65536)
        assert data.startswith(b"\x01b" + PROBE_MAGIC)
    finally:
        squatter.close()


@needs_draft
def test_zmq_udp_datagrams_during_opening_are_kept_in_order_and_probes_never_surface():
    """A peer already sending when a DISH opens (a restarted cloud, say): what arrives while the
    DISH waits for its probe is returned first, in order, and no probe reaches the node."""
    port = free_udp_port()
    stop = threading.Event()
    sent = []

    def keep_sending():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            i = 0
            while not stop.is_set():
                tx.sendto(b"\x01b" + f"early-{i:05d}".encode(), ("127.0.0.1", port))
                sent.append(i)
                i += 1
                time.sleep(0.001)

    sender = threading.Thread(target=keep_sending)
    sender.start()
    ep = None
    try:
        time.sleep(0.05)
        ep = open_endpoint(local=f"zmq+udp://127.0.0.1:{port}")
        time.sleep(0.05)
        stop.set()
        sender.join()
        got = []
        while wait_readable([ep], 0.5) == [0]:
            item = ep.recv(0)
            if item is None:
                break
            got.append(item[0])
        assert got, "nothing arrived after the DISH opened"
        assert all(g.startswith(b"early-") for g in got)  # no probe among them
        seqs = [int(g[6:]) for g in got]
        assert seqs == sorted(set(seqs))  # kept in order, none twice
        assert ep.counters.received == len(got)
    finally:
        stop.set()
        sender.join()
        if ep is not None:
            ep.close()


@needs_draft
def test_zmq_udp_radio_sending_at_once_loses_nothing():
    """A RADIO that sends right after it connects, before libzmq's I/O thread opened its socket."""
    url = f"zmq+udp://127.0.0.1:{free_udp_port()}"
    rx = open_endpoint(local=url)
    try:
        for round_ in range(5):
            tx = open_endpoint(peer=url)
            try:
                sent = [f"{round_}-{i}".encode() for i in range(50)]
                assert all(tx.send(d) for d in sent)
                got = [rx.recv(timeout=2.0) for _ in sent]
                assert [g[0] for g in got if g] == sent
            finally:
                tx.close()
    finally:
        rx.close()


@needs_draft
def test_zmq_udp_forged_headers_do_not_kill_the_process():
    """Datagrams with a broken ZeroMQ header: libzmq 4.3.4 unpatched aborts the whole process on a
    group length of 0x80 or more (scripts/build-zmq-draft.sh patches it). In a child process, so
    that an abort fails this test instead of ending the run."""
    port = free_udp_port()
    code = (
        "import sys\n"
        "from common.net.transport import open_endpoint\n"
        f"ep = open_endpoint(local='zmq+udp://127.0.0.1:{port}')\n"
        "print('ready', flush=True)\n"
        "got = ep.recv(timeout=10.0)\n"
        "print('got', got[0].decode() if got else None, flush=True)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "ready"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for forged in (b"", b"\xff" + bytes(20), b"\x80", b"\x05b", b"\x01cother-group"):
                tx.sendto(forged, ("127.0.0.1", port))
            time.sleep(0.2)
            tx.sendto(b"\x01bstill-alive", ("127.0.0.1", port))
        out, err = child.communicate(timeout=15)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == 0, err[-500:]
    assert out.strip() == "got still-alive"


@needs_draft
def test_zmq_udp_dish_takes_a_burst_larger_than_the_default_socket_buffer():
    """A frame's fragments arrive as one burst; libzmq's UDP engine, unpatched, ignores ZMQ_RCVBUF
    and leaves the kernel's default (about 208 KiB) that drops most of 2.4 MB."""
    port = free_udp_port()
    rx = open_endpoint(local=f"zmq+udp://127.0.0.1:{port}")
    n, size = 300, 8000
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            for i in range(n):
                tx.sendto(b"\x01b" + i.to_bytes(4, "big") * (size // 4), ("127.0.0.1", port))
        got = []
        while (item := rx.recv(timeout=1.0)) is not None:
            got.append(int.from_bytes(item[0][:4], "big"))
        assert got == list(range(n)), f"{len(got)} of {n} arrived"
    finally:
        rx.close()


# -- status REQ/REP and CPM PUB/SUB ------------------------------------------------------------------


def test_status_request_reply():
    counters = {"offered": 3, "name": "link"}
    responder = StatusResponder("tcp://127.0.0.1:*", lambda: counters)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            responder.handle(timeout=0.05)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        assert request_status(responder.url, timeout_s=2.0) == counters
        counters["offered"] = 4
        assert request_status(responder.url, timeout_s=2.0)["offered"] == 4
    finally:
        stop.set()
        th.join(2.0)
        responder.close()


def test_status_request_to_dead_peer_times_out():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="no status reply"):
        request_status(f"tcp://127.0.0.1:{port}", timeout_s=0.2)
    assert time.monotonic() - t0 < 1.5


def test_cpm_pub_sub_topic_per_vehicle():
    pub = CpmPublisher("tcp://127.0.0.1:*")
    sub = CpmSubscriber(pub.url, vehicles=["v1"])
    try:
        got = None
        deadline = time.monotonic() + 3.0
        while got is None and time.monotonic() < deadline:  # SUB joins asynchronously
            pub.publish("v2", b"not for you")
            pub.publish("v1", b"cpm-bytes")
            got = sub.recv(timeout=0.05)
        assert got == ("v1", b"cpm-bytes")
        while (more := sub.recv(timeout=0.05)) is not None:
            assert more[0] == "v1"
    finally:
        sub.close()
        pub.close()
