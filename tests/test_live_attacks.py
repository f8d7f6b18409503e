"""Spoofing and replay against a running cloud and vehicle with keys, over 127.0.0.1.

The vehicle (``--hmac-keys``) sends to the cloud through a small recording relay in this test (an
attacker on the path: it forwards both ways and keeps a copy of the vehicle's datagrams). While it
runs, an attacker on another port sends the cloud well-formed frames of vehicle 1 (encoded by the
real pipeline, so they would be computed and their CPMs published if accepted), unsigned or with a
wrong key, junk on vehicle 1's next sequence numbers, huge first fragments, and the captured real
datagrams again; and sends the vehicle forged replies (unsigned, with a wrong key, and the one
deep-nested reply that used to end it). Checked: every frame delivered, no forged CPM published
(the cloud processed and published only the vehicle's frames), nothing sent to the attacker, and
the drops counted by reason on both sides.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.net.status import request_status
from common.net.transport import free_port as transport_free_port
from common.wire.auth import KeyPair, generate_keys, write_key_file
from common.wire.fragments import Fragmenter
from common.wire.reply import REPLY_MAGIC, Reply, encode_reply

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 20
VID = 1


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    return transport_free_port(kind)  # outside the ephemeral range: see common.net.transport


class Relay(threading.Thread):
    """Forwards datagrams between one vehicle and the cloud and records the vehicle's."""

    def __init__(self, cloud: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.cloud = cloud
        self.vehicle: tuple[str, int] | None = None
        self.captured: list[bytes] = []
        self.stop = threading.Event()

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, src = self.sock.recvfrom(9000)
            except TimeoutError:
                continue
            if src == self.cloud:
                if self.vehicle is not None:
                    self.sock.sendto(data, self.vehicle)
            else:
                self.vehicle = src
                self.captured.append(data)
                self.sock.sendto(data, self.cloud)


def _forged_frame(seq: int) -> bytes:
    """A real, well-formed feature frame of vehicle 1 (CRC-only: the attacker has no key)."""
    from common.perception.model import build_model
    from common.perception.pipeline import VehiclePipeline

    model = build_model("test")
    vp = VehiclePipeline(model, vehicle_id=VID)
    try:
        return vp.process(
            model.example_inputs(), 5, "fp8", seq=seq, capture_time=time.time()
        ).frame.data
    finally:
        vp.close()


def _deep_reply() -> bytes:
    """A reply whose body nests a list about 1000 deep (1,141 bytes): the one-datagram kill."""
    return REPLY_MAGIC + b"\x01" + b"\x91" * 1000 + b"\xc0"


def _start(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    with log.open("ab") as f:
        return subprocess.Popen(
            [sys.executable, "-m", *args], cwd=ROOT, env=env, stdout=f, stderr=f
        )


def test_spoofed_and_replayed_datagrams_change_nothing_the_vehicle_sees(tmp_path):
    keys = tmp_path / "keys.json"
    write_key_file(keys, generate_keys([VID]))
    cloud_port, vehicle_port = free_port(), free_port()
    status = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    pub = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    cloud_addr = ("127.0.0.1", cloud_port)
    vehicle_addr = ("127.0.0.1", vehicle_port)
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    evil.bind(("127.0.0.1", 0))
    evil.settimeout(0.02)
    relay = Relay(cloud_addr)
    procs: list[subprocess.Popen] = []
    from common.net.transport import CpmSubscriber

    sub = None
    stolen: list[bytes] = []
    try:
        procs.append(_start(
            ["cloud", "serve", "--listen", f"udp://127.0.0.1:{cloud_port}", "--model", "test",
             "--status", status, "--pub", pub, "--hmac-keys", str(keys)],
            tmp_path / "cloud.log",
        ))  # fmt: skip
        deadline = time.monotonic() + 60
        while True:
            try:
                request_status(status, timeout_s=0.5)
                break
            except TimeoutError:
                assert procs[0].poll() is None, (tmp_path / "cloud.log").read_text()[-3000:]
                assert time.monotonic() < deadline, "the cloud never answered"
        sub = CpmSubscriber(pub)  # every vehicle's topic
        relay.start()
        forged = _forged_frame(seq=int(time.time() * 1e6))
        t_start = time.time()
        procs.append(_start(
            ["vehicle", "run", "--cloud", f"udp://127.0.0.1:{relay.port}",
             "--listen", f"udp://127.0.0.1:{vehicle_port}", "--model", "test",
             "--vehicle-id", str(VID), "--hmac-keys", str(keys), "--mode", "static",
             "--split", "5", "--precision", "fp8", "--period-ms", "150", "--lat-max-ms", "800",
             "--frames", str(FRAMES), "--out", str(tmp_path / "run")],
            tmp_path / "vehicle.log",
        ))  # fmt: skip
        wrong = KeyPair.from_psk(bytes(32))
        sent = 0
        rounds = 0
        while procs[1].poll() is None and time.time() - t_start < 120:
            rounds += 1
            # The vehicle's sequence numbers are its start time in microseconds, counting up.
            guess = int(t_start * 1e6) + rounds % 40
            attack = Fragmenter(VID, 1400).fragment(forged, guess)  # unsigned
            attack += Fragmenter(VID, 1400, wrong.up).fragment(forged, guess + 1)  # wrong key
            attack += Fragmenter(VID, 1400).fragment(b"junk" * 4, guess + 2)  # on next seqs
            attack.append(Fragmenter(VID, 1400).fragment(bytes(1 << 20), guess + 3)[0])  # huge
            attack += relay.captured[-5:]  # the vehicle's own datagrams, replayed
            for d in attack:
                evil.sendto(d, cloud_addr)
            lie = Reply("frame", VID, guess, objects=99, sent=time.time())
            lies = Fragmenter(VID, 1400).fragment(encode_reply(lie), guess)
            lies += Fragmenter(VID, 1400, wrong.down).fragment(encode_reply(lie), guess)
            lies += Fragmenter(VID, 1400).fragment(_deep_reply(), guess)
            for d in lies:
                evil.sendto(d, vehicle_addr)  # from elsewhere: not the vehicle's peer
                relay.sock.sendto(d, vehicle_addr)  # on the path: from the peer's own address
            sent += len(attack) + len(lies)
            try:  # (the timeout paces the attack: about 50 rounds a second)
                while True:
                    stolen.append(evil.recvfrom(9000)[0])
            except TimeoutError:
                pass
        assert procs[1].wait(30) == 0, (tmp_path / "vehicle.log").read_text()[-3000:]
        for d in relay.captured:  # every real datagram replayed once more, after the run
            evil.sendto(d, cloud_addr)
        time.sleep(0.5)
        st = request_status(status, timeout_s=2.0)
        (tmp_path / "cloud_status.json").write_text(json.dumps(st, indent=2))  # for a look after
        published = []
        while (got := sub.recv(timeout=0.2)) is not None:
            published.append(got)
    finally:
        relay.stop.set()
        if sub is not None:
            sub.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        evil.close()
    assert rounds >= 10 and sent > 100
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    rows = [json.loads(x) for x in (tmp_path / "run" / "telemetry.jsonl").read_text().splitlines()]
    # Delivery unchanged: every frame answered with its CPM, none forged.
    assert summary["frames"] == len(rows) == FRAMES
    assert summary["delivered"] >= FRAMES - 1, summary
    assert all(r["objects"] != 99 for r in rows)
    # The vehicle refused the forged replies before reassembly: by source, then by tag.
    bad = summary["node"]["bad_replies"]
    assert bad["wrong_source"] > 0 and bad["auth:no_tag"] > 0 and bad["auth:bad_tag"] > 0
    assert sum(bad.values()) >= rounds and set(bad) == {
        "wrong_source",
        "auth:no_tag",
        "auth:bad_tag",
    }
    assert summary["node"]["reply_reassembly"]["drops"] == {}
    # The cloud processed and published the vehicle's frames only, and answered nobody else.
    v = st["vehicles"][str(VID)]
    assert set(st["vehicles"]) == {str(VID)} and v["processed"] <= FRAMES
    assert v["processed"] >= FRAMES - 1 and v["errors"] == {}
    assert st["cpm_published"] == len(published) and all(vid == str(VID) for vid, _ in published)
    assert len(published) <= FRAMES * 2  # the test model's CPM fits one or two segments
    assert stolen == []
    drops = st["drops"]
    assert drops["auth:no_tag"] > 0 and drops["auth:bad_tag"] > 0
    assert drops["replay:closed"] + drops.get("replay:old", 0) >= len(relay.captured)
    assert not any(k.startswith("internal") for k in drops), drops


def test_a_node_run_insecure_says_once_that_anyone_can_impersonate_any_vehicle(tmp_path):
    import io

    from cloud.server import CloudServer
    from cloud.settings import CloudSettings
    from common.perception.model import build_model
    from vehicle.node import VehicleNode
    from vehicle.settings import VehicleSettings

    model = build_model("test")
    keys = tmp_path / "keys.json"
    write_key_file(keys, generate_keys([VID]))
    said = {}
    for name, hmac_keys in (("plain", None), ("keyed", keys)):
        insecure = hmac_keys is None  # keys by default: without, only with --insecure
        out = io.StringIO()
        cloud = CloudServer(
            CloudSettings(
                listen="udp://127.0.0.1:0", model="test", hmac_keys=hmac_keys, insecure=insecure
            ),
            model=model, out=out,
        )  # fmt: skip
        cloud.close()
        vout = io.StringIO()
        vehicle = VehicleNode(
            VehicleSettings(
                cloud=f"udp://127.0.0.1:{free_port()}", model="test", hmac_keys=hmac_keys,
                out=tmp_path / name, insecure=insecure,
            ),
            model=model, out=vout,
        )  # fmt: skip
        vehicle._close()
        said[name] = (out.getvalue(), vout.getvalue())
    cloud_text, vehicle_text = said["plain"]
    assert cloud_text.count("WARNING") == 1 and "impersonate any vehicle" in cloud_text
    assert vehicle_text.count("WARNING") == 1 and "impersonate any vehicle" in vehicle_text
    assert "--insecure" in cloud_text and "--insecure" in vehicle_text
    assert "WARNING" not in "".join(said["keyed"])
