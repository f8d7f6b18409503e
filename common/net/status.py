"""Status request/reply over ZeroMQ REQ/REP: a node answers with its counters as JSON.

The responder is polled from the node's own loop (``handle(timeout)``), never blocks it, and bounds
request size. The requester has a timeout and a fresh socket per request, so a dead or slow peer
never blocks the caller and a lost reply never wedges a REQ socket.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import zmq

from common.inputs import InputFileError, parse_json
from common.net.transport import TransportError, ZmqOwner

#: The largest status request a responder reads (a request is the word ``status``).
MAX_STATUS_REQUEST_BYTES = 4096
#: The largest status answer (a node's counters as JSON) a requester reads.
MAX_STATUS_REPLY_BYTES = 4 << 20


class StatusResponder(ZmqOwner):
    """REP socket bound to ``url`` (e.g. ``tcp://127.0.0.1:7001``) answering with ``provider()``."""

    def __init__(
        self,
        url: str,
        provider: Callable[[], dict[str, Any]],
        context: zmq.Context | None = None,
    ) -> None:
        self._open_context(context)
        self._sock = self._ctx.socket(zmq.REP)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, MAX_STATUS_REQUEST_BYTES)
        self._sock.setsockopt(zmq.SNDTIMEO, 100)
        try:
            self._sock.bind(url)
        except zmq.ZMQError as exc:
            self.close()
            raise TransportError(f"cannot bind status responder on {url!r}: {exc}") from exc
        self._provider = provider
        self.answered = 0

    @property
    def url(self) -> str:
        return self._sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def poll_handle(self) -> zmq.Socket:
        return self._sock

    def handle(self, timeout: float = 0.0) -> int:
        """Answer every pending request (waiting at most ``timeout`` s for the first)."""
        n = 0
        ms = max(0, int(timeout * 1000))
        while self._sock.poll(ms):
            ms = 0
            try:
                self._sock.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            try:
                body = json.dumps(self._provider(), default=str).encode()
            except Exception as exc:  # a provider bug must not take the node down
                body = json.dumps({"error": f"{type(exc).__name__}: {exc}"}).encode()
            try:
                self._sock.send(body)
            except zmq.ZMQError:
                break
            n += 1
        self.answered += n
        return n

    def close(self) -> None:
        self._close_zmq(self._sock)
        self._sock = None


def request_status(
    url: str, timeout_s: float = 1.0, context: zmq.Context | None = None
) -> dict[str, Any]:
    """Ask the node at ``url`` for its status. Raises TimeoutError when it does not answer in time."""
    ctx = context if context is not None else zmq.Context()
    sock = ctx.socket(zmq.REQ)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_STATUS_REPLY_BYTES)
        try:
            sock.connect(url)
        except zmq.ZMQError as exc:
            raise TransportError(
                f"cannot connect to {url!r} (e.g. tcp://HOST:PORT): {zmq.strerror(exc.errno)}"
            ) from None
        sock.send(b"status")
        if not sock.poll(max(1, int(timeout_s * 1000))):
            raise TimeoutError(f"no status reply from {url} within {timeout_s} s")
        reply = sock.recv()
    finally:
        sock.close(linger=0)
        if context is None:
            ctx.term()
    try:  # network input: bounded in depth as an operator's file (deep nesting, NaN refused)
        out = parse_json(reply.decode("utf-8"), f"status reply from {url}", allow_nan=True)
    except (InputFileError, UnicodeDecodeError) as exc:
        raise TransportError(f"status reply from {url} is not JSON: {str(exc)[:120]}") from None
    if not isinstance(out, dict):
        raise TransportError(f"status reply from {url} is not a JSON object")
    return out
