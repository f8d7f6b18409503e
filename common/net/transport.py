"""Datagram endpoints chosen by URL, and the CPM publish/subscribe helpers.

One wire format whatever the backend: a datagram is opaque bytes, at most
:data:`MAX_DATAGRAM_BYTES`.

* ``udp://HOST:PORT``: plain UDP sockets. An endpoint binds a local address (or an
  ephemeral port) and sends to a default peer or to the address a datagram came from.
* ``zmq+udp://HOST:PORT`` (every node's default): ZeroMQ RADIO/DISH over ZeroMQ's own UDP
  transport. It needs a libzmq built with the draft API (``zmq.has('draft')``);
  ``scripts/build-zmq-draft.sh`` (run by ``scripts/setup.sh``) builds one and pyzmq against it.
  The DISH binds the local address, the RADIO connects to the peer; there are no source
  addresses, so a reply needs a configured peer. Where the draft API is missing,
  :func:`open_endpoint` falls back to plain UDP on the same addresses and says so once
  (:data:`FALLBACK_NOTICE`); :class:`ZmqUdpEndpoint` itself raises :class:`DraftUnavailable`.

libzmq binds a DISH's UDP socket later, in its I/O thread, and if that bind fails (another socket
took the port since it was chosen) the DISH stays open and silently receives nothing; with
``SO_REUSEADDR``, which libzmq sets, a second DISH may even share the port and take its datagrams.
So a :class:`ZmqUdpEndpoint` checks that no socket holds its port before the bind, and returns only
once its DISH has received a probe datagram sent to its own address (:data:`READY_TIMEOUT_S`;
else :class:`TransportError`): a node's endpoint is attached when it is opened, and no early
datagram is lost to a DISH not yet bound. Datagrams from peers that arrive during that wait are
kept (at most :data:`PENDING_MAX`) and returned first. A RADIO needs no such wait: its pipe is
attached when it connects, and what it sends before the I/O thread opens its socket waits there.

ZeroMQ's UDP engine packs the group name and its length byte into one UDP datagram of at most 8192
bytes and silently truncates anything longer. With the one-byte group used here that leaves 8190
bytes, which is the limit both backends enforce, so a datagram that fits one fits the other.

Endpoints never block unless asked to wait: ``recv(timeout)`` returns ``None`` when nothing came.
:func:`wait_readable` waits on several endpoints (and status or CPM sockets) at once.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import select
import socket
import sys
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable
from urllib.parse import urlsplit

import zmq

from common.wire.fragments import MAX_DATAGRAM_BYTES
from common.wire.reply import MAX_CPM_BYTES

ZMQ_GROUP = "b"  # one byte: see the module docstring
BUILD_SCRIPT = "scripts/build-zmq-draft.sh"
SCHEMES = ("udp", "zmq+udp")
#: How long a zmq+udp endpoint waits for its DISH to receive its own probe when it opens.
READY_TIMEOUT_S = 5.0
PROBE_INTERVAL_S = 0.01  # a probe is sent again this often until one arrives
PROBE_MAGIC = b"bevsplit-dish-probe:"
#: Datagrams from peers kept while a DISH waits for its probe (more are counted and dropped).
PENDING_MAX = 1024
#: How long a peer's name may take to resolve when an endpoint opens (compose services start at
#: about the same time, and every zmq+udp node sends to another by name), and the retry interval.
RESOLVE_WAIT_S = 60.0
RESOLVE_RETRY_S = 0.5
_ABANDONED_CONTEXTS: list[zmq.Context] = []
FALLBACK_NOTICE = (
    "transport: zmq+udp:// needs pyzmq with ZeroMQ's draft API (zmq.has('draft') is False here; "
    f"bash {BUILD_SCRIPT} builds it): using plain udp:// on the same addresses"
)
_fallback_said = False  # see ZmqUdpEndpoint.__init__

Address = tuple[str, int]


class ZmqOwner:
    """What a ZeroMQ socket owner does alike: it uses the context it is given, or makes one and
    terminates it when it closes (once); its sockets close without lingering."""

    _own_ctx: bool
    _ctx: zmq.Context

    def _open_context(self, context: zmq.Context | None) -> None:
        self._own_ctx = context is None
        self._ctx = context if context is not None else zmq.Context()

    def _close_zmq(self, *sockets: zmq.Socket | None) -> None:
        """Close ``sockets`` (``None``: never opened, or closed already), then the context if it
        was made here."""
        for sock in sockets:
            if sock is not None:
                sock.close(linger=0)
        if self._own_ctx:
            self._ctx.term()
            self._own_ctx = False


class TransportError(Exception):
    """A transport could not be set up or used as asked."""


class DatagramTooLarge(TransportError, ValueError):
    """A datagram above :data:`MAX_DATAGRAM_BYTES` was handed to ``send``."""


class DraftUnavailable(TransportError):
    """``zmq+udp://`` was asked for but pyzmq/libzmq lack the draft API."""


@dataclass(frozen=True)
class EndpointUrl:
    scheme: str
    host: str
    port: int

    @property
    def address(self) -> Address:
        return (self.host, self.port)

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


def parse_url(url: str) -> EndpointUrl:
    """Parse ``udp://HOST:PORT`` or ``zmq+udp://HOST:PORT`` (``*`` means every interface)."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise TransportError(f"bad endpoint URL {url!r}: {exc}") from exc
    if parts.scheme not in SCHEMES:
        raise TransportError(
            f"bad endpoint URL {url!r}: scheme must be one of {', '.join(SCHEMES)}"
        )
    host = parts.hostname
    if not host or port is None or parts.path not in ("", "/") or parts.query:
        raise TransportError(f"bad endpoint URL {url!r}: expected {parts.scheme}://HOST:PORT")
    if host == "*":
        host = "0.0.0.0"
    return EndpointUrl(parts.scheme, host, port)


def has_zmq_draft() -> bool:
    """Whether ZeroMQ's draft sockets (RADIO/DISH, ``udp://``) are usable here."""
    return bool(zmq.has("draft")) and hasattr(zmq, "RADIO") and hasattr(zmq, "DISH")


def require_zmq_draft() -> None:
    if not has_zmq_draft():
        raise DraftUnavailable(
            f"zmq+udp:// needs pyzmq built against a libzmq with the draft API, but "
            f"zmq.has('draft') is False here (pyzmq {zmq.__version__}, libzmq "
            f"{zmq.zmq_version()}). Build one with `bash {BUILD_SCRIPT} [VENV]`, or use udp://."
        )


@dataclass
class EndpointCounters:
    sent: int = 0
    sent_bytes: int = 0
    send_failed: int = 0  # kernel buffer full or peer unreachable: the datagram is lost
    received: int = 0
    received_bytes: int = 0
    received_oversize: int = 0  # dropped: longer than MAX_DATAGRAM_BYTES
    errors: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "sent": self.sent,
            "sent_bytes": self.sent_bytes,
            "send_failed": self.send_failed,
            "received": self.received,
            "received_bytes": self.received_bytes,
            "received_oversize": self.received_oversize,
            "errors": dict(self.errors),
        }


@runtime_checkable
class DatagramEndpoint(Protocol):
    """What the nodes use, whatever the backend."""

    counters: EndpointCounters
    max_datagram: int

    @property
    def local_url(self) -> str | None: ...

    def send(self, data: bytes, addr: Address | None = None) -> bool: ...

    def recv(self, timeout: float | None = 0.0) -> tuple[bytes, Address | None] | None: ...

    def poll_handle(self) -> Any: ...

    def close(self) -> None: ...


def _check_payload(data: bytes) -> int:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"a datagram is bytes, not {type(data).__name__}")
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise DatagramTooLarge(
            f"datagram of {n} bytes exceeds the {MAX_DATAGRAM_BYTES}-byte limit of the wire format"
        )
    return n


def _resolve(url: EndpointUrl, wait_s: float = 0.0) -> Address:
    """``url``'s address; a name that does not resolve is tried again for ``wait_s`` seconds
    (docker compose registers a service's name only once its container runs)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            infos = socket.getaddrinfo(url.host, url.port, type=socket.SOCK_DGRAM)
            break
        except socket.gaierror as exc:
            if time.monotonic() >= deadline:
                raise TransportError(f"cannot resolve {url}: {exc}") from exc
            time.sleep(RESOLVE_RETRY_S)
    infos.sort(key=lambda i: i[0] != socket.AF_INET)  # prefer IPv4 where a name has both
    host, port = infos[0][4][:2]
    return (host, port)


class UdpEndpoint:
    """A plain UDP socket bound to ``local`` (else an ephemeral port), sending to ``peer`` by default."""

    max_datagram = MAX_DATAGRAM_BYTES

    def __init__(
        self,
        local: EndpointUrl | None = None,
        peer: EndpointUrl | None = None,
        rcvbuf_bytes: int = 4 << 20,
    ) -> None:
        # Names (docker compose service names) are resolved once here, not on every send.
        self._peer = _resolve(peer, RESOLVE_WAIT_S) if peer is not None else None
        local_addr = _resolve(local) if local is not None else None
        ref = local_addr or self._peer
        family = socket.AF_INET6 if ref is not None and ":" in ref[0] else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, rcvbuf_bytes)
            except OSError:  # pragma: no cover - a kernel limit; the default buffer still works
                pass
            if local_addr is not None:
                self._sock.bind(local_addr)
            else:
                self._sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"cannot bind UDP endpoint {local}: {exc}") from exc
        self._sock.setblocking(False)
        self.counters = EndpointCounters()

    @property
    def local_address(self) -> Address:
        return self._sock.getsockname()[:2]

    @property
    def local_url(self) -> str:
        host, port = self.local_address
        return str(EndpointUrl("udp", host, port))

    @property
    def peer_address(self) -> Address | None:
        """The peer's address as resolved when the endpoint was opened (None: no peer)."""
        return self._peer

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        """Send one datagram to ``addr`` (else the peer). False when the kernel dropped it."""
        n = _check_payload(data)
        dest = addr if addr is not None else self._peer
        if dest is None:
            raise TransportError("no destination: give addr or open the endpoint with a peer")
        try:
            self._sock.sendto(data, dest)
        except (BlockingIOError, ConnectionRefusedError, OSError) as exc:
            self.counters.send_failed += 1
            key = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
            self.counters.errors[key] = self.counters.errors.get(key, 0) + 1
            return False
        self.counters.sent += 1
        self.counters.sent_bytes += n
        return True

    def recv(self, timeout: float | None = 0.0) -> tuple[bytes, Address] | None:
        """One datagram and its source, or None if none came within ``timeout`` seconds
        (0: do not wait; None: wait for ever). Oversized datagrams are counted and dropped."""
        waits = timeout is None or timeout > 0
        if waits and not select.select([self._sock], [], [], timeout)[0]:
            return None
        while True:
            try:
                data, src = self._sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError as exc:  # e.g. ICMP port unreachable reported on the socket
                key = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
                self.counters.errors[key] = self.counters.errors.get(key, 0) + 1
                return None
            if len(data) > MAX_DATAGRAM_BYTES:
                self.counters.received_oversize += 1
                continue
            self.counters.received += 1
            self.counters.received_bytes += len(data)
            return data, src[:2]

    def poll_handle(self) -> int:
        return self._sock.fileno()

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()


class ZmqUdpEndpoint(ZmqOwner):
    """ZeroMQ RADIO/DISH over ZeroMQ's UDP transport: DISH bound to ``local``, RADIO to ``peer``."""

    max_datagram = MAX_DATAGRAM_BYTES

    def __init__(
        self,
        local: EndpointUrl | None = None,
        peer: EndpointUrl | None = None,
        context: zmq.Context | None = None,
        ready_timeout_s: float = READY_TIMEOUT_S,
        rcvbuf_bytes: int = 4 << 20,
        sndbuf_bytes: int = 4 << 20,
    ) -> None:
        require_zmq_draft()
        if local is None and peer is None:
            raise TransportError("a zmq+udp endpoint needs a local address, a peer, or both")
        local_addr = _resolve(local) if local is not None else None
        if local_addr is not None:
            _check_port_free(local_addr, local)  # type: ignore[arg-type]
        self._open_context(context)
        self._dish: zmq.Socket | None = None
        self._radio: zmq.Socket | None = None
        self._local = local
        try:
            if local is not None:
                self._dish = self._ctx.socket(zmq.DISH)
                self._dish.setsockopt(zmq.LINGER, 0)
                self._dish.setsockopt(zmq.RCVHWM, 10_000)
                # Applied to the UDP socket by the patched libzmq (scripts/build-zmq-draft.sh).
                self._dish.setsockopt(zmq.RCVBUF, rcvbuf_bytes)
                self._dish.bind(f"udp://{local.host}:{local.port}")
                self._dish.join(ZMQ_GROUP)
            if peer is not None:
                self._radio = self._ctx.socket(zmq.RADIO)
                self._radio.setsockopt(zmq.LINGER, 0)
                self._radio.setsockopt(zmq.SNDHWM, 10_000)
                self._radio.setsockopt(zmq.SNDBUF, sndbuf_bytes)
                host, port = _resolve(peer, RESOLVE_WAIT_S)  # libzmq resolves once, at once
                host = f"[{host}]" if ":" in host else host
                self._radio.connect(f"udp://{host}:{port}")
        except zmq.ZMQError as exc:
            self.close()
            raise TransportError(f"cannot open zmq+udp endpoint ({local}, {peer}): {exc}") from exc
        self.counters = EndpointCounters()
        self._pending: deque[bytes] = deque()
        self._probe: bytes | None = None
        if self._dish is not None:
            try:
                self._await_dish(local_addr, ready_timeout_s)  # type: ignore[arg-type]
            except BaseException:
                # After a DISH's failed bind, libzmq's zmq_ctx_term never returns (libzmq 4.3):
                # the sockets are closed and the context is kept (a collected context would
                # terminate itself) until the process exits.
                if self._own_ctx:
                    _ABANDONED_CONTEXTS.append(self._ctx)
                    self._own_ctx = False
                self.close()
                raise

    @property
    def local_url(self) -> str | None:
        return str(self._local) if self._local is not None else None

    @property
    def peer_address(self) -> None:
        """None: ZeroMQ carries no source addresses to compare with."""
        return None

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        n = _check_payload(data)
        if addr is not None:
            raise TransportError("zmq+udp endpoints send only to their configured peer")
        if self._radio is None:
            raise TransportError("this zmq+udp endpoint has no peer to send to")
        try:
            self._radio.send(bytes(data), group=ZMQ_GROUP, flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            self.counters.send_failed += 1
            key = zmq.strerror(exc.errno) if exc.errno else "ZMQError"
            self.counters.errors[key] = self.counters.errors.get(key, 0) + 1
            return False
        self.counters.sent += 1
        self.counters.sent_bytes += n
        return True

    def _await_dish(self, addr: Address, timeout: float) -> None:
        """Send probes to the DISH's own address until one arrives (see the module docstring)."""
        assert self._dish is not None
        host, port = addr
        wildcard = {"0.0.0.0": "127.0.0.1", "::": "::1"}
        target = (wildcard.get(host, host), port)
        self._probe = PROBE_MAGIC + os.urandom(8).hex().encode()
        group = ZMQ_GROUP.encode()
        wire = bytes([len(group)]) + group + self._probe
        family = socket.AF_INET6 if ":" in target[0] else socket.AF_INET
        deadline = time.monotonic() + timeout
        with socket.socket(family, socket.SOCK_DGRAM) as tx:
            while True:
                with contextlib.suppress(OSError):  # a kernel refusal: the next probe may pass
                    tx.sendto(wire, target)
                if self._dish.poll(max(1, round(PROBE_INTERVAL_S * 1000))):
                    while True:
                        try:
                            data = self._dish.recv(flags=zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        if data == self._probe:
                            return
                        self._keep_pending(data)
                if time.monotonic() >= deadline:
                    raise TransportError(
                        f"zmq+udp endpoint {self._local} received none of its own probes within "
                        f"{timeout:g} s: another socket holds udp port {port}, or it is not "
                        "reachable here"
                    )

    def _keep_pending(self, data: bytes) -> None:
        if len(self._pending) < PENDING_MAX:
            self._pending.append(data)
        else:
            self.counters.errors["pending_overflow"] = (
                self.counters.errors.get("pending_overflow", 0) + 1
            )

    @property
    def has_pending(self) -> bool:
        """Datagrams kept while the DISH waited for its probe, not yet returned by ``recv``."""
        return bool(self._pending)

    def recv(self, timeout: float | None = 0.0) -> tuple[bytes, None] | None:
        if self._pending:
            data = self._pending.popleft()
        else:
            data = self._recv_dish(timeout)
            if data is None:
                return None
        self.counters.received += 1
        self.counters.received_bytes += len(data)
        return data, None

    def _recv_dish(self, timeout: float | None) -> bytes | None:
        if self._dish is None:
            return None
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            try:
                data = self._dish.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                if not self._dish.poll(None if left is None else max(1, round(left * 1000))):
                    return None
                continue
            if data == self._probe:  # a late duplicate of the probe sent at opening
                continue
            return data

    def poll_handle(self) -> Any:
        return self._dish

    def close(self) -> None:
        self._close_zmq(self._dish, self._radio)
        self._dish = self._radio = None


def _check_port_free(addr: Address, url: EndpointUrl) -> None:
    """Raise unless a socket without ``SO_REUSEADDR`` can bind ``addr`` now: no socket holds it
    (libzmq's own bind, with ``SO_REUSEADDR``, would share the port with another DISH, or fail out
    of sight)."""
    family = socket.AF_INET6 if ":" in addr[0] else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        try:
            s.bind(addr)
        except OSError as exc:
            raise TransportError(
                f"cannot bind zmq+udp endpoint {url}: {exc.strerror or exc}"
            ) from exc


#: Ports :func:`free_port` picks from: below Linux's default ephemeral range (32768-60999), so no
#: socket bound to port 0 anywhere on the machine takes one between the pick and the bind.
FREE_PORT_RANGE = (20000, 32767)
_port_rng = random.SystemRandom()  # not seeded: parallel processes must pick different ports


def free_port(kind: int = socket.SOCK_DGRAM, host: str = "127.0.0.1") -> int:
    """A port that a socket of ``kind`` can bind on ``host`` now, for a node started later.

    Ports come from :data:`FREE_PORT_RANGE`, outside the kernel's ephemeral range: a port the kernel
    hands out for port 0 may be handed to another process's socket before the node binds it, and
    a zmq+udp DISH would then fail its bind (see the module docstring)."""
    low, high = FREE_PORT_RANGE
    for _ in range(200):
        port = _port_rng.randint(low, high)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        return port
    raise TransportError(f"no free port in {low}-{high} on {host}")


def open_endpoint(local: str | None = None, peer: str | None = None) -> DatagramEndpoint:
    """A datagram endpoint bound to ``local`` and sending to ``peer`` by default (either may be
    omitted); the URL scheme picks the backend, and both URLs must share it."""
    lu = parse_url(local) if local else None
    pu = parse_url(peer) if peer else None
    schemes = {u.scheme for u in (lu, pu) if u is not None}
    if len(schemes) > 1:
        raise TransportError(f"local {local!r} and peer {peer!r} use different transports")
    scheme = schemes.pop() if schemes else "udp"
    if scheme == "zmq+udp":
        if has_zmq_draft():
            return ZmqUdpEndpoint(lu, pu)
        _say_fallback()
        lu = EndpointUrl("udp", lu.host, lu.port) if lu is not None else None
        pu = EndpointUrl("udp", pu.host, pu.port) if pu is not None else None
    return UdpEndpoint(lu, pu)


def _say_fallback() -> None:
    """One line, once per process: zmq+udp:// asked for, plain UDP used (no draft ZeroMQ)."""
    global _fallback_said
    if not _fallback_said:
        _fallback_said = True
        print(FALLBACK_NOTICE, file=sys.stderr, flush=True)


def wait_readable(handles: Sequence[Any], timeout: float | None) -> list[int]:
    """Wait until any of ``handles`` (socket fds, zmq sockets, or objects with ``poll_handle()``)
    is readable, at most ``timeout`` seconds (None: for ever). Returns the indices that are."""
    poller = zmq.Poller()
    resolved: list[Any] = []
    pending = [i for i, h in enumerate(handles) if getattr(h, "has_pending", False)]
    for h in handles:
        r = h.poll_handle() if hasattr(h, "poll_handle") else h
        resolved.append(r)
        if r is not None:
            poller.register(r, zmq.POLLIN)
    ms = 0 if pending else None if timeout is None else max(0, round(timeout * 1000))
    events = dict(poller.poll(ms))
    ready = {i for i, r in enumerate(resolved) if r is not None and events.get(r, 0) & zmq.POLLIN}
    return sorted(ready.union(pending))


# -- CPM publish/subscribe (ZeroMQ PUB/SUB over TCP or IPC) ----------------------------------------

CPM_TOPIC_PREFIX = b"cpm/"


def cpm_topic(vehicle_id: str | int) -> bytes:
    return CPM_TOPIC_PREFIX + str(vehicle_id).encode() + b"/"


class CpmPublisher(ZmqOwner):
    """PUB socket: every CPM under topic ``cpm/<vehicle>/`` for other stations. Never blocks: a slow
    subscriber loses messages at the high-water mark rather than stalling the cloud."""

    def __init__(self, url: str, context: zmq.Context | None = None, hwm: int = 1000) -> None:
        self._open_context(context)
        self._sock = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SNDHWM, hwm)
        try:
            self._sock.bind(url)
        except zmq.ZMQError as exc:
            self.close()
            raise TransportError(f"cannot bind CPM publisher on {url!r}: {exc}") from exc
        self.published = 0
        self.dropped = 0

    @property
    def url(self) -> str:
        return self._sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def publish(self, vehicle_id: str | int, cpm: bytes) -> bool:
        try:
            self._sock.send_multipart([cpm_topic(vehicle_id), cpm], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1
            return False
        self.published += 1
        return True

    def close(self) -> None:
        self._close_zmq(self._sock)
        self._sock = None


class CpmSubscriber(ZmqOwner):
    """SUB socket for the CPMs of ``vehicles`` (all vehicles when empty)."""

    def __init__(
        self,
        url: str,
        vehicles: Iterable[str | int] = (),
        context: zmq.Context | None = None,
    ) -> None:
        self._open_context(context)
        self._sock = self._ctx.socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, MAX_CPM_BYTES)  # per message part: one CPM
        topics = [cpm_topic(v) for v in vehicles] or [CPM_TOPIC_PREFIX]
        for t in topics:
            self._sock.setsockopt(zmq.SUBSCRIBE, t)
        self._sock.connect(url)
        self.bad = 0

    def poll_handle(self) -> zmq.Socket:
        return self._sock

    def recv(self, timeout: float | None = 0.0) -> tuple[str, bytes] | None:
        """(vehicle id, CPM bytes), or None when nothing came within ``timeout`` seconds."""
        ms = None if timeout is None else max(0, int(timeout * 1000))
        while self._sock.poll(ms):
            parts = self._sock.recv_multipart(flags=zmq.NOBLOCK)
            ms = 0
            if len(parts) != 2 or not parts[0].startswith(CPM_TOPIC_PREFIX):
                self.bad += 1
                continue
            vid = parts[0][len(CPM_TOPIC_PREFIX) :].rstrip(b"/").decode("utf-8", "replace")
            return vid, parts[1]
        return None

    def close(self) -> None:
        self._close_zmq(self._sock)
