"""The cloud node's datagram handling in-process (no threads started): limits and key policy."""

from __future__ import annotations

import json

import pytest

from cloud.server import CloudServer
from cloud.settings import CloudSettings
from common.wire.fragments import Fragmenter
from common.wire.reply import Probe, encode_probe


@pytest.fixture
def make_server(tmp_path):
    made = []

    def make(**kw):
        s = CloudSettings(listen="udp://127.0.0.1:0", model="test", **kw)
        server = CloudServer(s)
        made.append(server)
        return server

    yield make
    for s in made:
        s.close()


def test_vehicles_beyond_the_limit_are_dropped(make_server):
    server = make_server(max_vehicles=2)
    for vid in (1, 2, 3):
        (d,) = Fragmenter(vid).fragment(encode_probe(Probe(vid, 10, 0.0)), 10)
        out = server._on_datagram(d, ("127.0.0.1", 9), now=1.0)
        assert len(out) == (0 if vid == 3 else 1)  # probes are answered at once
    assert set(server.vehicles) == {1, 2} and server.drops == {"too_many_vehicles": 1}
    # After the idle time a silent vehicle gives its place up.
    (d,) = Fragmenter(3).fragment(encode_probe(Probe(3, 11, 0.0)), 11)
    server._on_datagram(d, ("127.0.0.1", 9), now=1.0 + server.settings.vehicle_idle_s + 1)
    assert 3 in server.vehicles and server.forgotten["vehicles"] == 1


def test_with_hmac_keys_unknown_vehicles_are_dropped(make_server, tmp_path):
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps({"5": "00" * 16}))
    server = make_server(hmac_keys=keys)
    (d,) = Fragmenter(6).fragment(encode_probe(Probe(6, 1, 0.0)), 1)
    assert server._on_datagram(d, ("127.0.0.1", 9), 1.0) == []
    assert server.drops == {"unknown_vehicle": 1} and not server.vehicles
    (d,) = Fragmenter(5).fragment(encode_probe(Probe(5, 1, 0.0)), 1)
    ((_, reply, _),) = server._on_datagram(d, ("127.0.0.1", 9), 1.0)
    assert reply.kind == "pong" and reply.seq == 1


@pytest.mark.parametrize(
    ("text", "match"),
    [("[]", "JSON object"), ('{"x": "00"}', "integer id"), ('{"1": "00"}', ">= 16 bytes"),
     ("{", "cannot read")],
)  # fmt: skip
def test_bad_key_files_are_named(tmp_path, text, match):
    keys = tmp_path / "keys.json"
    keys.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        CloudSettings(hmac_keys=keys).load_hmac_keys()
    assert "keys.json" in str(info.value)


def test_probe_mismatch_and_unknown_messages_are_counted(make_server):
    server = make_server()
    (d,) = Fragmenter(4).fragment(encode_probe(Probe(4, 99, 0.0)), 3)  # seq differs
    assert server._on_datagram(d, None, 1.0) == []
    (d,) = Fragmenter(4).fragment(b"JUNK" + bytes(10), 4)
    assert server._on_datagram(d, None, 1.0) == []
    assert server.drops == {"probe:mismatch": 1, "message:unknown": 1}


def test_settings_come_from_the_environment(monkeypatch, tmp_path):
    from vehicle.settings import VehicleSettings

    monkeypatch.setenv("BEVSPLIT_CLOUD_MODEL", "test")
    monkeypatch.setenv("BEVSPLIT_CLOUD_QUEUE_DEPTH", "3")
    assert (CloudSettings().model, CloudSettings().queue_depth) == ("test", 3)
    assert CloudSettings(queue_depth=1).queue_depth == 1  # flags (arguments) win
    monkeypatch.setenv("BEVSPLIT_VEHICLE_CLOUD", "udp://link:5000")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_MODE", "static")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_SPLIT", "3")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_OUT", str(tmp_path))
    v = VehicleSettings()
    assert (v.cloud, v.mode, v.split, v.out) == ("udp://link:5000", "static", 3, tmp_path)
    with pytest.raises(ValueError, match="static mode needs --split"):
        VehicleSettings(split=None)
    with pytest.raises(ValueError, match="oracle"):
        VehicleSettings(estimator="oracle")
