"""Per-datagram authentication (the MAC, directions, the signed wire format), the replay window,
key files and ``bevsplit keys generate``."""

from __future__ import annotations

import hmac
import json
import stat

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from bevsplit.cli import app
from common.wire.auth import (
    TAG_BYTES,
    DatagramKey,
    Direction,
    KeyFileError,
    KeyPair,
    ReplayWindow,
    generate_keys,
    load_key_file,
    parse_key_file,
    vehicle_key,
    write_key_file,
)
from common.wire.fragments import (
    FLAG_MAC,
    HEADER_BYTES,
    DatagramError,
    DropReason,
    Fragmenter,
    FrameComplete,
    Reassembler,
    fragment_count,
    parse_datagram,
)
from vehicle.settings import VehicleSettings
from vehicle.sources import vehicle_key as settings_key

PSK = bytes(range(32))
runner = CliRunner()


# ----------------------------------------------------------------------------------- the MAC


def test_the_tag_is_hmac_sha256_truncated_with_a_key_derived_per_direction():
    body = b"header and payload" * 50
    for direction in Direction:
        derived = hmac.digest(PSK, f"bevsplit datagram {direction.value}".encode(), "sha256")
        expected = hmac.digest(derived, body, "sha256")[:TAG_BYTES]
        key = DatagramKey(PSK, direction)
        assert key.tag(body) == key.tag(body[:7], body[7:]) == expected
        assert key.sign(body[:30], body[30:]) == body + expected
        assert key.verify(body + expected)


def test_a_datagram_signed_one_way_does_not_verify_the_other_way_or_with_another_key():
    pair, other = KeyPair.from_psk(PSK), KeyPair.from_psk(bytes(32))
    (up,) = Fragmenter(1, 1400, pair.up).fragment(b"a frame", 5)
    (down,) = Fragmenter(1, 1400, pair.down).fragment(b"a frame", 5)
    assert up != down  # same header and payload, another tag
    assert pair.up.verify(up) and pair.down.verify(down)
    assert not pair.down.verify(up) and not pair.up.verify(down)  # no reflection
    assert not other.up.verify(up)


def test_every_changed_byte_of_a_signed_datagram_fails_verification():
    key = KeyPair.from_psk(PSK).up
    (good,) = Fragmenter(9, 200, key).fragment(bytes(range(100)), 77)
    assert key.verify(good)
    for i in range(len(good)):
        for flip in (0x01, 0x80):
            bad = good[:i] + bytes([good[i] ^ flip]) + good[i + 1 :]
            assert not key.verify(bad), i
    assert not key.verify(good[:-1]) and not key.verify(good + b"\x00")
    assert not key.verify(b"") and not key.verify(good[-TAG_BYTES:])


def test_short_keys_are_refused_and_keys_never_show_in_repr():
    with pytest.raises(ValueError, match="at least 16 bytes"):
        DatagramKey(bytes(15), Direction.VEHICLE_TO_CLOUD)
    key = DatagramKey(PSK, Direction.CLOUD_TO_VEHICLE)
    assert repr(key) == "DatagramKey(c2v)" and PSK.hex() not in repr(KeyPair.from_psk(PSK))


# ---------------------------------------------------------------------- the signed wire format


@pytest.mark.parametrize("size", [47, 200, 1400, 8190])
def test_signed_datagrams_carry_the_flag_and_a_tag_and_reassemble_byte_exact(size):
    key = KeyPair.from_psk(PSK).up
    frame = bytes(range(256)) * 40
    frag = Fragmenter(3, size, key)
    dgrams = frag.fragment(frame, 12)
    assert len(dgrams) == frag.count(len(frame)) == fragment_count(len(frame), size, 46)
    assert frag.wire_bytes(len(frame)) == sum(map(len, dgrams)) == len(frame) + 46 * len(dgrams)
    r = Reassembler()
    events = []
    for d in dgrams:
        assert len(d) <= size and d[3] == FLAG_MAC and key.verify(d)
        parsed = parse_datagram(d)
        assert parsed.tagged and len(parsed.payload) == len(d) - HEADER_BYTES - TAG_BYTES
        events += r.receive(d, 0.0)
    (done,) = events
    assert isinstance(done, FrameComplete) and done.data == frame and done.fragments == len(dgrams)


def test_the_format_of_a_tagged_datagram_is_checked_without_a_key():
    (good,) = Fragmenter(3, 1400, KeyPair.from_psk(PSK).up).fragment(b"x" * 100, 1)
    cases = {
        DropReason.LENGTH_MISMATCH: good[:-1],  # the tag cut short
        DropReason.BAD_FLAGS: good[:3] + bytes([FLAG_MAC | 0x02]) + good[4:],
    }
    for reason, data in cases.items():
        with pytest.raises(DatagramError) as info:
            parse_datagram(data)
        assert info.value.reason == reason
    # A tag flag on an untagged datagram: its payload length no longer matches.
    (plain,) = Fragmenter(3, 1400).fragment(b"x" * 100, 1)
    with pytest.raises(DatagramError) as info:
        parse_datagram(plain[:3] + bytes([FLAG_MAC]) + plain[4:])
    assert info.value.reason == DropReason.LENGTH_MISMATCH
    with pytest.raises(ValueError, match=r"\[47, 8190\]"):
        Fragmenter(3, 46, KeyPair.from_psk(PSK).up)


# ------------------------------------------------------------------------------ replay window


def test_the_window_refuses_closed_and_old_messages_and_lets_in_flight_ones_pass():
    w = ReplayWindow(8)
    assert w.check(100) is None
    w.accept(100)
    assert w.check(100) is None  # its other datagrams, while it is in flight
    w.accept(101)
    w.close(100)
    assert w.check(100) == "closed" and w.check(101) is None
    assert w.check(99) == "closed"  # below the first message the window saw
    assert w.check(94) == "closed" and w.check(93) == "old"  # the window: 94 .. 101
    w.accept(105)
    assert w.check(102) is None and w.check(104) is None  # reordered: not seen yet
    assert w.check(100) == "closed" and w.check(97) == "old"
    w.accept(10**12)  # a restarted vehicle: its start time in microseconds
    assert w.check(10**12) is None and w.check(105) == "old" and w.highest == 10**12
    w.close(10**12)
    assert w.check(10**12) == "closed" and w.check(10**12 + 1) is None


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    ops=st.lists(st.tuples(st.sampled_from(["accept", "close"]), st.integers(0, 40)), max_size=60),
    size=st.integers(1, 16),
)
def test_the_window_agrees_with_a_set_of_closed_messages(ops, size):
    """Against a model: what is closed (or below the first message) stays refused while in the
    window, what is below the window is old, everything else passes."""
    w = ReplayWindow(size)
    closed: set[int] = set()
    top = first = None
    for op, seq in ops:
        if op == "accept":
            if w.check(seq) is not None:
                continue  # the protocol accepts only what passed
            w.accept(seq)
        else:
            if w.check(seq) is not None:
                continue
            w.close(seq)
            closed.add(seq)
        first = seq if first is None else first
        top = seq if top is None else max(top, seq)
        for s in range(0, 60):
            want = None
            if s <= top:
                shut = s in closed or s < first
                want = "old" if top - s >= size else ("closed" if shut else None)
            assert w.check(s) == want, (s, top)


# --------------------------------------------------------------------------------- key files


def test_generated_keys_are_fresh_32_bytes_and_written_owner_only(tmp_path):
    keys = generate_keys(range(1, 4))
    assert sorted(keys) == [1, 2, 3] and all(len(k) == 32 for k in keys.values())
    assert len(set(keys.values())) == 3 and generate_keys([1])[1] != keys[1]
    path = tmp_path / "keys.json"
    write_key_file(path, keys)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert json.loads(path.read_text()) == {str(v): k.hex() for v, k in keys.items()}
    assert load_key_file(path) == keys and vehicle_key(path, 2) == keys[2]
    with pytest.raises(FileExistsError):
        write_key_file(path, keys)
    path.chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):  # readable by others: refused
        load_key_file(path)
    write_key_file(path, generate_keys([5]), overwrite=True)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and list(load_key_file(path)) == [5]
    with pytest.raises(KeyFileError, match="no key for vehicle 9"):
        vehicle_key(path, 9)


@pytest.mark.parametrize(
    ("text", "match"),
    [("[]", "JSON object"), ("{}", "JSON object"), ('{"x": "00"}', "decimal number"),
     ('{"1": "00"}', ">= 16 bytes"), ('{"-1": "' + "00" * 16 + '"}', "decimal number"),
     ("{", "not valid JSON"), ('{"' + "9" * 5000 + '": 1}', "decimal number"),
     ('{"1": 5}', "hex key"), ('{"4294967296": "' + "00" * 16 + '"}', "uint32"),
     ('{"01": "' + "00" * 16 + '"}', "decimal number"),  # "1" and "01" would be one vehicle
     ('{"1_0": "' + "00" * 16 + '"}', "decimal number"),  # int() reads it as 10
     ('{"1": "' + "00" * 16 + '", "1": "' + "11" * 16 + '"}', "appears twice"),
     ("[" * 100_000, "nested"), ('{"1": NaN}', "not valid JSON")],
)  # fmt: skip
def test_malformed_key_files_are_named_and_quoted_bounded(text, match):
    with pytest.raises(KeyFileError, match=match) as info:
        parse_key_file(text, "k.json")
    assert str(info.value).startswith("k.json: ") and len(str(info.value)) < 200


def test_keys_generate_writes_the_cloud_key_file_format(tmp_path):
    out = tmp_path / "sub" / "keys.json"
    result = runner.invoke(app, ["keys", "generate", "--vehicles", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    keys = load_key_file(out)
    assert sorted(keys) == [1, 2, 3] and stat.S_IMODE(out.stat().st_mode) == 0o600
    again = runner.invoke(app, ["keys", "generate", "--vehicles", "3", "--out", str(out)])
    assert again.exit_code == 2 and "exists" in again.output and load_key_file(out) == keys
    kept = runner.invoke(app, ["keys", "generate", "--vehicles", "3", "--out", str(out), "--keep"])
    assert kept.exit_code == 0 and load_key_file(out) == keys
    args = ["keys", "generate", "--vehicles", "2", "--first-id", "7", "--out", str(out), "--force"]
    assert runner.invoke(app, args).exit_code == 0
    assert sorted(load_key_file(out)) == [7, 8]


def test_a_vehicle_reads_its_own_key_from_the_key_file(tmp_path):
    path = tmp_path / "keys.json"
    keys = generate_keys([1, 2])
    write_key_file(path, keys)
    assert settings_key(VehicleSettings(vehicle_id=2, hmac_keys=path)) == keys[2]
    assert settings_key(VehicleSettings(hmac_key=PSK.hex())) == PSK
    assert settings_key(VehicleSettings(insecure=True)) is None
    with pytest.raises(ValueError, match="give one of --hmac-key, --hmac-key-file and"):
        VehicleSettings(hmac_key=PSK.hex(), hmac_keys=path)
    hexfile = tmp_path / "key.hex"
    hexfile.write_text(PSK.hex() + "\n")
    hexfile.chmod(0o600)
    assert settings_key(VehicleSettings(hmac_key_file=hexfile)) == PSK
    hexfile.chmod(0o640)
    with pytest.raises(ValueError, match="chmod 600"):
        settings_key(VehicleSettings(hmac_key_file=hexfile))
    with pytest.raises(ValueError, match=r"no keys: .*bevsplit keys generate.*--insecure"):
        VehicleSettings()
    with pytest.raises(ValueError, match="no key for vehicle 3"):
        settings_key(VehicleSettings(vehicle_id=3, hmac_keys=path))
