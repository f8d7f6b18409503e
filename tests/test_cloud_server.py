"""The cloud node's driver and settings: a real server on 127.0.0.1 with the ``test`` model,
driven through its socket only. The protocol's rules are tested in test_cloud_protocol.py."""

from __future__ import annotations

import json
import socket
import threading

import pytest

from cloud.protocol import FailureKind
from cloud.server import CloudServer, classify
from cloud.settings import CloudSettings
from common.codec.frame import FrameDecodeError
from common.perception.model import FrameMetaError, build_model
from common.perception.pipeline import VehiclePipeline
from common.wire.auth import KeyPair
from common.wire.fragments import Fragmenter, Reassembler
from common.wire.reply import Probe, ReplyStatus, decode_reply, encode_probe

STATUS_KEYS = {
    "node", "model", "uptime_s", "listen", "vehicles", "drops", "reassembly_drops",
    "forgotten_vehicles", "processed", "replies_sent", "reply_datagrams_failed", "queued",
    "cpm_published", "endpoint",
}  # fmt: skip


@pytest.fixture(scope="module")
def model():
    return build_model("test")


@pytest.fixture
def serving(model):
    """A running server (its loop in a thread) and a UDP socket that talks to it."""
    made = []

    def start(**kw):
        kw.setdefault("insecure", "hmac_keys" not in kw)
        s = CloudSettings(listen="udp://127.0.0.1:0", model="test", duration_s=60, **kw)
        server = CloudServer(s, model=model)
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(10.0)
        sock.bind(("127.0.0.1", 0))
        made.append((server, thread, sock))
        port = int(server.local_url.rsplit(":", 1)[1])
        return server, sock, ("127.0.0.1", port)

    yield start
    for server, thread, sock in made:
        server.stop()
        thread.join(10.0)
        sock.close()
        assert not thread.is_alive()


def recv_reply(sock: socket.socket):
    r = Reassembler()
    while True:
        data, _ = sock.recvfrom(9000)
        for ev in r.receive(data, 0.0):
            return decode_reply(ev.data)


@pytest.mark.live
def test_the_driver_computes_a_real_frame_and_answers_probes_through_its_socket(model, serving):
    server, sock, addr = serving()
    vp = VehiclePipeline(model, vehicle_id=3)
    try:
        out = vp.process(model.example_inputs(), 2, "fp16", seq=11, capture_time=1.7e9)
    finally:
        vp.close()
    for d in Fragmenter(3, 1400).fragment(out.frame.data, 11):
        sock.sendto(d, addr)
    reply = recv_reply(sock)
    assert reply.ok and (reply.vehicle_id, reply.seq) == (3, 11) and reply.cpm
    assert reply.arrival.bytes == len(out.frame.data) and reply.arrival.last <= reply.sent
    assert set(reply.timings) == {"decompression", "head", "cpm"}
    (d,) = Fragmenter(3).fragment(encode_probe(Probe(3, 12, 0.0)), 12)
    sock.sendto(d, addr)
    pong = recv_reply(sock)
    assert (pong.kind, pong.seq) == ("pong", 12)
    st = server.status_report()
    assert set(st) >= STATUS_KEYS and st["node"] == "cloud" and st["model"] == "test"
    assert st["vehicles"]["3"]["processed"] == 1 and st["replies_sent"] == 2
    assert st["drops"] == {} and st["endpoint"]["received"] >= 2
    json.dumps(st)  # the status goes out as JSON


@pytest.mark.live
def test_the_driver_answers_a_garbage_frame_with_bad_frame(serving):
    _, sock, addr = serving()
    for d in Fragmenter(66, 1400).fragment(b"BSFR" + bytes(4) + (66).to_bytes(4) + bytes(200), 7):
        sock.sendto(d, addr)
    reply = recv_reply(sock)
    assert (reply.vehicle_id, reply.seq, reply.status) == (66, 7, ReplyStatus.BAD_FRAME)


@pytest.mark.live
def test_hmac_keys_reach_the_protocol(serving, tmp_path):
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps({"5": "00" * 16}))
    keys.chmod(0o600)
    server, sock, addr = serving(hmac_keys=keys)
    assert server.protocol.config.key_ids == {5}
    up = KeyPair.from_psk(bytes(16)).up
    (d,) = Fragmenter(5, 1400, up).fragment(encode_probe(Probe(5, 1, 0.0)), 1)
    sock.sendto(d, addr)
    assert recv_reply(sock).kind == "pong"


def test_compute_errors_are_classified_for_the_protocol():
    assert classify(FrameDecodeError("bad_crc", "x")) == (FailureKind.BAD_FRAME, "bad_crc")
    assert classify(FrameMetaError("ego", "x")) == (FailureKind.BAD_CONTENT, "FrameMetaError")
    assert classify(RuntimeError("x")) == (FailureKind.INTERNAL, "RuntimeError")


@pytest.mark.parametrize(
    ("text", "match"),
    [("[]", "JSON object"), ('{"x": "00"}', "decimal number"), ('{"1": "00"}', ">= 16 bytes"),
     ("{", "cannot read")],
)  # fmt: skip
def test_bad_key_files_are_named(tmp_path, text, match):
    keys = tmp_path / "keys.json"
    keys.write_text(text)
    keys.chmod(0o600)
    with pytest.raises(ValueError, match=match) as info:
        CloudSettings(hmac_keys=keys).load_hmac_keys()
    assert "keys.json" in str(info.value)


def test_settings_come_from_the_environment(monkeypatch, tmp_path):
    from vehicle.settings import VehicleSettings

    monkeypatch.setenv("BEVSPLIT_CLOUD_MODEL", "test")
    monkeypatch.setenv("BEVSPLIT_CLOUD_QUEUE_DEPTH", "3")
    assert (CloudSettings(insecure=True).model, CloudSettings(insecure=True).queue_depth) == (
        "test",
        3,
    )
    assert CloudSettings(insecure=True, queue_depth=1).queue_depth == 1  # flags (arguments) win
    monkeypatch.setenv("BEVSPLIT_VEHICLE_CLOUD", "udp://link:5000")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_MODE", "static")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_SPLIT", "3")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_OUT", str(tmp_path))
    v = VehicleSettings(insecure=True)
    assert (v.cloud, v.mode, v.split, v.out) == ("udp://link:5000", "static", 3, tmp_path)
    with pytest.raises(ValueError, match="static mode needs --split"):
        VehicleSettings(insecure=True, split=None)
    with pytest.raises(ValueError, match="oracle"):
        VehicleSettings(insecure=True, estimator="oracle")
