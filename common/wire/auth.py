"""Per-datagram authentication, replay windows and key files (sans-IO).

**The MAC.** With a pre-shared key every datagram of the wire format (:mod:`common.wire.fragments`:
frame and probe fragments from the vehicle, reply and pong fragments from the cloud) ends in a
:data:`TAG_BYTES`-byte tag over its header and payload: keyed BLAKE2b with a 16-byte digest
(``hashlib.blake2b(header + payload, key=k, digest_size=16)``). Why this construction, measured on
this project's machine (2 shared cores, Python 3.11, 1400-byte datagrams, microseconds per MAC;
``bevsplit bench fragments`` prints the figures again):

==============================================  ===========
keyed BLAKE2b-128, one call                      ~2.0
HMAC-SHA256 (``hmac.digest``) truncated to 16    ~2.4
HMAC-SHA256, a keyed object copied per datagram  ~2.1
keyed BLAKE2s-128                                ~3.0
==============================================  ===========

Keyed BLAKE2b is a MAC by design (the key is absorbed as the first block, no nested hash as in
HMAC), so one C call per datagram does it, with no per-call key set-up in Python; it is the
fastest of what the standard library offers at this size and leaves fragment + reassembly well
above 1 Gbit/s. A 16-byte tag (128 bits) is beyond forgery by guessing; a longer one only costs
wire bytes. Poly1305 or AES-GMAC would be faster per byte but are not in the standard library.
Tags are compared with :func:`hmac.compare_digest`.

**Keys and directions.** A vehicle's pre-shared key (at least :data:`MIN_KEY_BYTES`; ``bevsplit
keys generate`` makes 32 random bytes) is never used as the datagram key itself: each direction has
its own key derived from it, ``BLAKE2b-256(psk, person=label)`` with the labels ``bevsplit dgm
v2c`` (vehicle to cloud) and ``bevsplit dgm c2v`` (cloud to vehicle) (:class:`Direction`). So a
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
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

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

    @property
    def label(self) -> bytes:
        return f"bevsplit dgm {self.value}".encode()  # 16 bytes: BLAKE2b's personalisation size


class DatagramKey:
    """The MAC key of one vehicle in one direction: signs and verifies whole datagrams."""

    __slots__ = ("_key", "direction")

    def __init__(self, psk: bytes, direction: Direction) -> None:
        if len(psk) < MIN_KEY_BYTES:
            raise ValueError(f"a key must be at least {MIN_KEY_BYTES} bytes, got {len(psk)}")
        self.direction = direction
        self._key = hashlib.blake2b(psk, digest_size=32, person=direction.label).digest()

    def tag(self, body: bytes | bytearray | memoryview) -> bytes:
        """The tag of ``body`` (a datagram's header and payload)."""
        return hashlib.blake2b(body, key=self._key, digest_size=TAG_BYTES).digest()

    def sign(self, body: bytes) -> bytes:
        """``body`` with its tag appended."""
        return body + hashlib.blake2b(body, key=self._key, digest_size=TAG_BYTES).digest()

    def verify(self, datagram: bytes | bytearray | memoryview) -> bool:
        """Whether ``datagram`` ends in the tag of what comes before it."""
        view = memoryview(datagram)
        if len(view) < TAG_BYTES:
            return False
        body, tag = view[:-TAG_BYTES], view[-TAG_BYTES:]
        return hmac.compare_digest(self.tag(body), tag)

    def __repr__(self) -> str:  # never the key
        return f"DatagramKey({self.direction.value})"


@dataclass(frozen=True)
class KeyPair:
    """Both directions' keys of one vehicle."""

    up: DatagramKey  # vehicle -> cloud
    down: DatagramKey  # cloud -> vehicle

    @classmethod
    def from_psk(cls, psk: bytes) -> KeyPair:
        return cls(
            DatagramKey(psk, Direction.VEHICLE_TO_CLOUD),
            DatagramKey(psk, Direction.CLOUD_TO_VEHICLE),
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
        if top is None:
            self.highest = seq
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
    ``FileExistsError`` if it exists and ``overwrite`` is false."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an overwritten file keeps its old mode otherwise
        os.write(fd, key_file_text(keys).encode())
    finally:
        os.close(fd)


def parse_key_file(text: str, source: str) -> dict[int, bytes]:
    """The keys of a key file's ``text``; :class:`KeyFileError` naming ``source`` and the entry."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise KeyFileError(f"{source}: not JSON: {exc}") from None
    if not isinstance(data, dict) or not data:
        raise KeyFileError(f"{source}: expected a JSON object of vehicle id -> hex key")
    keys: dict[int, bytes] = {}
    for k, v in data.items():
        entry = repr(k[:_QUOTE_CHARS])
        try:
            vid, key = int(k), bytes.fromhex(v)
        except (TypeError, ValueError):
            raise KeyFileError(f"{source}: entry {entry}: need an integer id and hex key") from None
        if not 0 <= vid < 1 << 32 or len(key) < MIN_KEY_BYTES:
            raise KeyFileError(
                f"{source}: entry {entry}: id must be uint32, key >= {MIN_KEY_BYTES} bytes"
            )
        keys[vid] = key
    return keys


def load_key_file(path: Path) -> dict[int, bytes]:
    """The keys in the file at ``path`` (:func:`parse_key_file`)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{path}: cannot read the key file: {exc}") from None
    return parse_key_file(text, str(path))


def vehicle_key(path: Path, vehicle_id: int) -> bytes:
    """Vehicle ``vehicle_id``'s key from a key file."""
    keys = load_key_file(path)
    try:
        return keys[vehicle_id]
    except KeyError:
        raise KeyFileError(f"{path}: no key for vehicle {vehicle_id}") from None
