"""Per-datagram authentication, replay windows and key files (sans-IO).

**The MAC.** With a pre-shared key every datagram of the wire format (:mod:`common.wire.fragments`:
frame and probe fragments from the vehicle, reply and pong fragments from the cloud) ends in a
:data:`TAG_BYTES`-byte tag over its header and payload: HMAC-SHA256 (RFC 2104) truncated to its
first 128 bits, computed from the key's inner and outer SHA-256 states, which are made once per
key and copied per datagram. Why this construction, measured on this project's machine (2 shared
cores with SHA extensions, Python 3.11, OpenSSL's SHA-256, a 1400-byte datagram, microseconds per
tag, best of 15 interleaved rounds; ``bevsplit bench fragments`` prints them again):

=================================================  =====
HMAC-SHA256/128, inner/outer states copied (used)   1.57
keyed BLAKE2b-128, a keyed state copied             1.81
keyed BLAKE2b-128, one call                         1.96
HMAC-SHA256/128, ``hmac.new(...).copy()``           2.10
HMAC-SHA256/128, ``hmac.digest`` (one call)         2.41
keyed BLAKE2s-128                                   ~3.0
(plain SHA-256 of the same bytes, no key)           1.15
=================================================  =====

SHA-256 runs on the CPU's SHA instructions through OpenSSL, so the HMAC costs one SHA-256 of the
datagram plus two state copies and one 32-byte block, less than BLAKE2b in software; ``hmac.digest``
and ``hmac.new`` lose that lead to their per-call key set-up and Python wrapper. (Without SHA
instructions keyed BLAKE2b would be the faster; the benchmark shows both.) 128 bits of tag are
beyond forgery by guessing (RFC 2104 allows truncation to half the hash); more would only cost wire
bytes. Poly1305 or AES-GMAC are faster per byte but not in the standard library. Tags are compared
with :func:`hmac.compare_digest`.

**Keys and directions.** A vehicle's pre-shared key (at least :data:`MIN_KEY_BYTES`; ``bevsplit
keys generate`` makes 32 random bytes) is never used as the datagram key itself: each direction has
its own key derived from it, ``HMAC-SHA256(psk, label)`` with the labels ``bevsplit datagram v2c``
(vehicle to cloud) and ``bevsplit datagram c2v`` (cloud to vehicle) (:class:`Direction`), and
``bevsplit datagram l2c`` for a vehicle's datagram as the keyed link relays it: the link checks
the vehicle's tag and replaces it with one under this key, so the cloud knows which of two
authentic copies came through the link (its reply address follows those, see
:mod:`cloud.protocol`), while a copy sent to it from elsewhere carries the vehicle's tag. So a
reply captured on the downlink cannot be reflected to the cloud as a frame (or a frame back to a
vehicle as a reply), and the datagram MAC and the frame's end-to-end HMAC-SHA256
(:mod:`common.codec.frame`, which keeps the raw key) never share a key.

**Replay windows.** :class:`ReplayWindow` is the cloud's per-vehicle sliding window over message
sequence numbers (frames and probes share a vehicle's counter), in the manner of DTLS and IPsec:
the highest sequence number seen and a bitmap of the ``size`` below it. A message's datagrams all
carry its sequence number, so a bit does not mean "seen" but "closed": set when the message is
complete, lost or given up, after which every datagram of it is refused (``replay:closed``), as is
anything ``size`` or more below the highest (``replay:old``). Datagrams of a message still in
flight pass the window (the reassembler drops exact duplicates). The window moves only on
authenticated datagrams (the MAC is checked first), so junk cannot flush it, whatever its amount.

How it meets the rest of the protocol:

- *A new window* (the cloud has not heard from the vehicle since it started) counts everything
  below the first message it sees as closed: a frame captured before a cloud restart is refused as
  soon as the vehicle's first datagram since has come. Windows live in memory, so the cloud
  persists each window's high-water mark (``--replay-state``, written whenever a new message
  moves it) and starts a restarted node's windows there (:meth:`ReplayWindow.restored`): a replay
  of anything the vehicle sent before the restart is refused (``replay:closed``/``replay:old``),
  even before the vehicle's first datagram since.
- *A restarted vehicle* starts its sequence numbers at its start time in microseconds, far above
  anything it sent before (a vehicle sends far fewer than 10**6 messages a second), so its first
  datagram moves the window there and all of its previous run becomes ``old``. A vehicle whose
  clock went back by more than its previous run's messages is refused ``replay:old`` until the
  cloud restarts: keep clocks monotonic across restarts.
- *The reassembler's frames in flight* are unaffected by the window moving up; a frame still in
  flight when ``size`` newer messages have come loses its later datagrams (``replay:old``) and
  expires as incomplete. Every frame the reassembler completes, gives up or evicts is closed in
  the window, and so are the frames in flight of a vehicle that gives its slot up (the window
  itself stays, one per key, for the node's life).
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import json
import os
import re
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from common.inputs import InputFileError, parse_json, read_text

TAG_BYTES = 16
MIN_KEY_BYTES = 16
#: Bytes of a key made by :func:`generate_keys`.
GENERATED_KEY_BYTES = 32
#: Messages a replay window spans below its highest sequence number.
DEFAULT_WINDOW = 1024
#: How much of a key file's content an error message quotes.
_QUOTE_CHARS = 40


class Direction(StrEnum):
    """Which way a datagram goes; each has its own key (see the module docstring)."""

    VEHICLE_TO_CLOUD = "v2c"
    CLOUD_TO_VEHICLE = "c2v"
    #: A vehicle's datagram as the keyed link relays it to the cloud (re-tagged by the link).
    LINK_TO_CLOUD = "l2c"

    @property
    def label(self) -> bytes:
        return f"bevsplit datagram {self.value}".encode()


_BLOCK = 64  # SHA-256's block size (RFC 2104's B)


class DatagramKey:
    """The MAC key of one vehicle in one direction: signs and verifies whole datagrams
    (HMAC-SHA256/128 from precomputed inner and outer states: see the module docstring)."""

    __slots__ = ("_inner", "_outer", "direction")

    def __init__(self, psk: bytes, direction: Direction) -> None:
        if len(psk) < MIN_KEY_BYTES:
            raise ValueError(f"a key must be at least {MIN_KEY_BYTES} bytes, got {len(psk)}")
        self.direction = direction
        key = hmac.digest(psk, direction.label, "sha256").ljust(_BLOCK, b"\0")  # 32 < 64 bytes
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in key))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))

    def tag(self, *parts: bytes | bytearray | memoryview) -> bytes:
        """The tag of the concatenation of ``parts`` (a datagram's header and payload)."""
        inner = self._inner.copy()
        for p in parts:
            inner.update(p)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_BYTES]

    def sign(self, header: bytes, payload: bytes | memoryview = b"") -> bytes:
        """``header + payload`` with its tag appended."""
        inner = self._inner.copy()
        inner.update(header)
        inner.update(payload)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return b"".join((header, payload, outer.digest()[:TAG_BYTES]))

    def verify(self, datagram: bytes | bytearray | memoryview) -> bool:
        """Whether ``datagram`` ends in the tag of what comes before it."""
        if len(datagram) < TAG_BYTES:
            return False
        view = memoryview(datagram)
        inner = self._inner.copy()
        inner.update(view[:-TAG_BYTES])
        outer = self._outer.copy()
        outer.update(inner.digest())
        return hmac.compare_digest(outer.digest()[:TAG_BYTES], view[-TAG_BYTES:])

    def __repr__(self) -> str:  # never the key
        return f"DatagramKey({self.direction.value})"


@dataclass(frozen=True)
class KeyPair:
    """Both directions' keys of one vehicle, and the key its datagrams are re-tagged with by
    the keyed link (``relayed``: the cloud tells a datagram that came through the link from a
    copy of the vehicle's sent from elsewhere)."""

    up: DatagramKey  # vehicle -> cloud (or -> link)
    down: DatagramKey  # cloud -> vehicle
    relayed: DatagramKey  # link -> cloud: the vehicle's datagram, re-tagged by the link

    @classmethod
    def from_psk(cls, psk: bytes) -> KeyPair:
        return cls(
            DatagramKey(psk, Direction.VEHICLE_TO_CLOUD),
            DatagramKey(psk, Direction.CLOUD_TO_VEHICLE),
            DatagramKey(psk, Direction.LINK_TO_CLOUD),
        )


class ReplayWindow:
    """A sliding window over one vehicle's message sequence numbers (module docstring)."""

    __slots__ = ("_closed", "highest", "size")

    def __init__(self, size: int = DEFAULT_WINDOW) -> None:
        if size < 1:
            raise ValueError(f"a replay window spans >= 1 message, got {size}")
        self.size = size
        self.highest: int | None = None
        self._closed = 0  # bit i: message highest - i is closed

    @classmethod
    def restored(cls, highest: int, size: int = DEFAULT_WINDOW) -> ReplayWindow:
        """A window whose vehicle sent up to message ``highest`` before this node (re)started (a
        persisted high-water mark): that message and everything below it count as closed."""
        w = cls(size)
        w.highest = highest
        w._closed = (1 << size) - 1
        return w

    def check(self, seq: int) -> str | None:
        """Why a datagram of message ``seq`` is a replay (``"old"``, ``"closed"``), or None."""
        top = self.highest
        if top is None or seq > top:
            return None
        back = top - seq
        if back >= self.size:
            return "old"
        return "closed" if self._closed >> back & 1 else None

    def accept(self, seq: int) -> None:
        """An authenticated datagram of ``seq`` passed :meth:`check`: move the window up to it."""
        top = self.highest
        if top is None:  # a new window: everything below the first message counts as closed
            self.highest = seq
            self._closed = ((1 << self.size) - 1) & ~1
        elif seq > top:
            shift = seq - top
            self._closed = (
                (self._closed << shift) & ((1 << self.size) - 1) if shift < self.size else 0
            )
            self.highest = seq

    def close(self, seq: int) -> None:
        """Message ``seq`` is complete or lost: refuse its datagrams from now on."""
        top = self.highest
        if top is None or seq > top:  # not accepted yet (cannot happen in the protocol)
            self.accept(seq)
            top = seq
        back = top - seq
        if back < self.size:
            self._closed |= 1 << back


# ------------------------------------------------------------------------------------ key files


class KeyFileError(ValueError):
    """A key file could not be read or is malformed (the message names the file and entry)."""


#: A vehicle id in a key file: canonical decimal (no sign, no leading zero, no ``_``), so that
#: ``"1"`` and ``"01"`` cannot name the same vehicle twice and ``"1_0"`` does not read as 10.
_CANONICAL_ID = re.compile(r"0|[1-9][0-9]{0,9}")
#: A key file larger than this is no key file (a 32-byte key is 64 hex digits an entry).
MAX_KEY_FILE_BYTES = 16 << 20
#: Permission bits a key file must not have: readable, writable or runnable by group or others.
#: Such a file is refused (as ssh refuses an unprotected private key), not merely warned about:
#: a warning in a log nobody reads leaves the keys readable.
OPEN_MODE_BITS = 0o077
#: Said by a node started without keys and without ``--insecure`` (the settings refuse it).
NO_KEYS = (
    "no keys: every datagram must be authenticated; make a key file with `bevsplit keys generate "
    "--vehicles N --out keys.json` and pass --hmac-keys keys.json, or pass --insecure to run "
    "without (any host can then impersonate any vehicle)"
)


def fingerprint(key: bytes) -> str:
    """What logs, summaries and status replies show of a key: the first 8 hex digits of its
    SHA-256 (never the key)."""
    return hashlib.sha256(key).hexdigest()[:8]


def generate_keys(vehicle_ids: Iterable[int]) -> dict[int, bytes]:
    """A fresh random key (:data:`GENERATED_KEY_BYTES`, from :mod:`secrets`) per vehicle."""
    keys = {}
    for vid in vehicle_ids:
        if not 0 <= vid < 1 << 32:
            raise ValueError(f"vehicle id {vid} is not a uint32")
        keys[vid] = secrets.token_bytes(GENERATED_KEY_BYTES)
    return keys


def key_file_text(keys: Mapping[int, bytes]) -> str:
    """The key file format: ``{"<vehicle id>": "<hex key>"}`` (the cloud's ``--hmac-keys``)."""
    return json.dumps({str(vid): key.hex() for vid, key in sorted(keys.items())}, indent=2) + "\n"


def write_key_file(path: Path, keys: Mapping[int, bytes], *, overwrite: bool = False) -> None:
    """Write ``keys`` to ``path``, readable by its owner only (mode 0600 from the start);
    ``FileExistsError`` if it exists and ``overwrite`` is false. A symbolic link at ``path`` is
    never followed (``OSError`` ELOOP with ``overwrite``): its target is not overwritten."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | (os.O_TRUNC if overwrite else os.O_EXCL)
    if overwrite and os.path.islink(path):
        raise OSError(errno.ELOOP, "is a symbolic link (not followed: remove it first)")
    fd = os.open(path, flags, 0o600)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file")
        os.fchmod(fd, 0o600)  # an overwritten file keeps its old mode otherwise
        os.write(fd, key_file_text(keys).encode())
    finally:
        os.close(fd)


def _named(source: str, what: str, exc: Exception) -> str:
    """``source: what: detail``, the detail without ``source`` again."""
    detail = str(exc)
    if detail.startswith(source):
        detail = detail[len(source) :].lstrip(":").lstrip()
    return f"{source}: {what}: {detail}"


def parse_key_file(text: str, source: str) -> dict[int, bytes]:
    """The keys of a key file's ``text``; :class:`KeyFileError` naming ``source`` and the entry."""
    try:
        data = parse_json(text, source)
    except InputFileError as exc:
        raise KeyFileError(_named(source, "cannot read the key file", exc)) from None
    if not isinstance(data, dict) or not data:
        raise KeyFileError(f"{source}: expected a JSON object of vehicle id -> hex key")
    keys: dict[int, bytes] = {}
    for k, v in data.items():
        entry = repr(k[:_QUOTE_CHARS])
        if not _CANONICAL_ID.fullmatch(k):
            raise KeyFileError(
                f"{source}: entry {entry}: a vehicle id is a decimal number without sign, "
                'leading zeros or separators (e.g. "1")'
            )
        try:
            vid, key = int(k), bytes.fromhex(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise KeyFileError(f"{source}: entry {entry}: need an integer id and hex key") from None
        if not 0 <= vid < 1 << 32 or len(key) < MIN_KEY_BYTES:
            raise KeyFileError(
                f"{source}: entry {entry}: id must be uint32, key >= {MIN_KEY_BYTES} bytes"
            )
        keys[vid] = key
    return keys


def check_private(path: Path, what: str = "key file") -> None:
    """Refuse a secret's file that group or others may access (:data:`OPEN_MODE_BITS`)."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if stat.S_ISREG(mode) and mode & OPEN_MODE_BITS:
        raise KeyFileError(
            f"{path}: the {what} is accessible by group or others (mode "
            f"{stat.S_IMODE(mode):04o}); restrict it with `chmod 600 {path}`"
        )


def load_key_file(path: Path) -> dict[int, bytes]:
    """The keys in the file at ``path`` (:func:`parse_key_file`): a regular file (a FIFO is
    refused at once, not waited on), private to its owner (:func:`check_private`)."""
    check_private(path)
    try:
        text = read_text(path, MAX_KEY_FILE_BYTES)
    except InputFileError as exc:
        raise KeyFileError(_named(str(path), "cannot read the key file", exc)) from None
    return parse_key_file(text, str(path))


def read_key_hex(path: Path) -> str:
    """A single hex key from a file (the vehicle's ``--hmac-key-file``), private to its owner."""
    check_private(path, "key")
    try:
        return read_text(path, 4096).strip()
    except InputFileError as exc:
        raise KeyFileError(_named(str(path), "cannot read the key", exc)) from None


def vehicle_key(path: Path, vehicle_id: int) -> bytes:
    """Vehicle ``vehicle_id``'s key from a key file."""
    keys = load_key_file(path)
    try:
        return keys[vehicle_id]
    except KeyError:
        raise KeyFileError(f"{path}: no key for vehicle {vehicle_id}") from None
