"""Datagram endpoints (plain UDP, ZeroMQ RADIO/DISH over UDP), status REQ/REP and CPM PUB/SUB."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from common.net.status import StatusResponder, request_status
from common.net.transport import (
    BUILD_SCRIPT,
    MAX_DATAGRAM_BYTES,
    CpmPublisher,
    CpmSubscriber,
    DatagramTooLarge,
    DraftUnavailable,
    TransportError,
    UdpEndpoint,
    has_zmq_draft,
    open_endpoint,
    parse_url,
    wait_readable,
)

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


@pytest.mark.skipif(has_zmq_draft(), reason="this pyzmq has the draft API")
def test_zmq_udp_without_draft_names_the_build_script():
    with pytest.raises(DraftUnavailable, match=r"build-zmq-draft\.sh"):
        open_endpoint(local="zmq+udp://127.0.0.1:5000")


@needs_draft
def test_zmq_udp_round_trip_both_ways():
    pa, pb = free_udp_port(), free_udp_port()
    a = open_endpoint(local=f"zmq+udp://127.0.0.1:{pa}", peer=f"zmq+udp://127.0.0.1:{pb}")
    b = open_endpoint(local=f"zmq+udp://127.0.0.1:{pb}", peer=f"zmq+udp://127.0.0.1:{pa}")
    try:
        time.sleep(0.1)  # let the RADIO's UDP engine attach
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
