"""docker-compose.yml run without an engine: each service's command as a local process.

Service names become 127.0.0.1, 0.0.0.0 binds become 127.0.0.1, the compose ports are remapped to
free ones, the image's paths to this test's folder (the mounted key file to one made by
``bevsplit keys generate``, as the file's header says to), and the model to the small ``test``
configuration; everything else (commands, variable names, URLs) is the file's own.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from common.net.transport import free_port

#: Real processes, sockets or time: run with the live set (``pytest -m live``).
pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
GPU_OVERRIDE = ROOT / "docker-compose.gpu.yml"


def _compose_binary() -> Path | None:
    """Docker Compose v2 as bundled by PyPI's compose-go (its wrapper script exits 0 whatever
    happens, so the binary is called)."""
    try:
        import compose  # compose-go's package
    except ImportError:
        return None
    binary = Path(compose.__file__).parent / "docker-compose"
    return binary if binary.is_file() else None


def _free_port(kind: int) -> int:
    return free_port(kind)


def _load() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_declares_the_three_nodes_from_one_image():
    services = _load()["services"]
    assert set(services) == {"cloud", "link", "vehicle"}
    for name, svc in services.items():
        assert svc["command"][:3] == ["bevsplit", name, "serve" if name == "cloud" else "run"]
        assert svc["build"] == "." and svc["image"] == "bevsplit:latest"
        assert all(k.startswith(f"BEVSPLIT_{name.upper()}_") for k in svc["environment"])
    assert "./runs:/runs" in services["vehicle"]["volumes"]
    # Secure by default: both ends of the data plane authenticate with the mounted key file.
    for name, option in (
        ("cloud", "BEVSPLIT_CLOUD_HMAC_KEYS"),
        ("link", "BEVSPLIT_LINK_HMAC_KEYS"),
        ("vehicle", "BEVSPLIT_VEHICLE_HMAC_KEYS"),
    ):
        assert services[name]["environment"][option] == "/keys/keys.json"
        assert "./keys:/keys:ro" in services[name]["volumes"]
    assert (ROOT / "Dockerfile").is_file()
    # The data plane is ZeroMQ's UDP transport; each node replies to a configured address.
    env = {k: v for svc in services.values() for k, v in svc["environment"].items()}
    for key in ("CLOUD_LISTEN", "CLOUD_REPLY_TO", "LINK_VEHICLE_LISTEN", "LINK_VEHICLE_PEER",
                "LINK_CLOUD", "LINK_CLOUD_LISTEN", "VEHICLE_CLOUD", "VEHICLE_LISTEN"):  # fmt: skip
        assert env[f"BEVSPLIT_{key}"].startswith("zmq+udp://"), key


def test_compose_gives_the_nodes_time_to_write_their_summaries():
    """`compose stop` sends SIGTERM, then SIGKILL after stop_grace_period (10 s by default)."""
    services = _load()["services"]
    for name, svc in services.items():
        grace = svc["stop_grace_period"]
        assert re.fullmatch(r"\d+s", grace) and int(grace[:-1]) >= 30, name
    assert services["cloud"]["environment"]["BEVSPLIT_CLOUD_SUMMARY"].startswith("/runs/")
    assert services["link"]["environment"]["BEVSPLIT_LINK_SUMMARY"].startswith("/runs/")


def test_dockerignore_keeps_environments_runs_and_caches_out_of_the_build():
    ignored = {
        line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }  # fmt: skip
    assert {".venv", "runs", "keys", ".git", "**/__pycache__", ".pytest_cache"} <= ignored
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11", dockerfile, re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}", dockerfile, re.M)


@pytest.mark.parametrize("files", [[COMPOSE], [COMPOSE, GPU_OVERRIDE]], ids=["base", "gpu"])
def test_docker_compose_config_accepts_the_file(files, tmp_path):
    binary = _compose_binary()
    if binary is None:
        pytest.skip("compose-go (Docker Compose v2) is not installed: pip install compose-go")
    args = [str(binary), "--project-directory", str(ROOT)]
    for f in files:
        args += ["-f", str(f)]
    r = subprocess.run([*args, "config", "--format", "json"], capture_output=True, text=True,
                       timeout=60, env={**os.environ, "DOCKER_HOST": "unix:///nonexistent"})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "WARN" not in r.stderr, r.stderr
    config = json.loads(r.stdout)
    assert set(config["services"]) == {"cloud", "link", "vehicle"}
    cloud = config["services"]["cloud"]
    devices = cloud.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices")
    if GPU_OVERRIDE in files:
        assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
        assert all("deploy" not in config["services"][n] for n in ("link", "vehicle"))
    else:
        assert devices is None
    # A broken file is refused (the binary's exit status is what this test relies on).
    bad = tmp_path / "bad.yml"
    bad.write_text("services:\n  cloud:\n    stop_grace_period: soon\n")
    r = subprocess.run([str(binary), "-f", str(bad), "config", "-q"], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode != 0


def _localise(services: dict, tmp: Path, trace: Path) -> dict[str, dict[str, str]]:
    ports: dict[str, int] = {}
    envs: dict[str, dict[str, str]] = {}
    names = "|".join(map(re.escape, services))

    def remap(value: str) -> str:
        value = re.sub(rf"(udp|tcp)://({names}|0\.0\.0\.0)(?=:)", r"\1://127.0.0.1", value)

        def port(m: re.Match) -> str:
            key = f"{m.group(1)}:{m.group(2)}"
            if key not in ports:
                kind = socket.SOCK_DGRAM if m.group(1).startswith("udp") else socket.SOCK_STREAM
                ports[key] = _free_port(kind)
            return f"{m.group(1)}://127.0.0.1:{ports[key]}"

        value = re.sub(r"(udp|tcp)://127\.0\.0\.1:(\d+)", port, value)
        value = re.sub(r"/opt/bevsplit/traces/[\w.-]+\.csv", str(trace), value)
        value = value.replace("/keys/", f"{tmp}/keys/")
        return value.replace("/runs/", f"{tmp}/runs/")

    for name, svc in services.items():
        env = {k: remap(str(v)) for k, v in svc["environment"].items()}
        for key in list(env):
            if key.endswith("_MODEL"):
                env[key] = "test"
            if key.endswith(
                "_CHECKPOINT"
            ):  # the trained micro model's: the test model runs random weights
                del env[key]
        envs[name] = env
    return envs


def test_compose_services_run_as_local_processes(tmp_path):
    from common.adaptation.traces import synth_trace, write_csv

    services = _load()["services"]
    trace = tmp_path / "trace.csv"
    write_csv(synth_trace(mean_mbps=60, std_mbps=20, duration_s=60, seed=1), trace)
    envs = _localise(services, tmp_path, trace)
    exe = shutil.which("bevsplit", path=str(Path(sys.executable).parent)) or "bevsplit"
    keys = tmp_path / "keys" / "keys.json"
    made = subprocess.run(
        [exe, "keys", "generate", "--vehicles", "1", "--out", str(keys)], capture_output=True
    )
    assert made.returncode == 0, made.stderr
    envs["vehicle"].update(
        BEVSPLIT_VEHICLE_DURATION_S="6", BEVSPLIT_VEHICLE_PERIOD_MS="400", BEVSPLIT_VEHICLE_LAT_MAX_MS="800"
    )  # fmt: skip
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    try:
        for name in ("cloud", "link", "vehicle"):  # the depends_on order
            cmd = [exe, *services[name]["command"][1:]]
            logs[name] = (tmp_path / f"{name}.log").open("w")
            env = {k: v for k, v in os.environ.items() if not k.startswith("BEVSPLIT_")}
            procs[name] = subprocess.Popen(
                cmd, env={**env, **envs[name]}, stdout=logs[name], stderr=subprocess.STDOUT
            )
            if name == "cloud":
                from common.net.status import request_status

                url = envs["cloud"]["BEVSPLIT_CLOUD_STATUS"]
                deadline = time.monotonic() + 60
                while True:
                    try:
                        request_status(url, timeout_s=0.5)
                        break
                    except TimeoutError:
                        assert procs["cloud"].poll() is None, (tmp_path / "cloud.log").read_text()
                        assert time.monotonic() < deadline, "the cloud never answered"
        assert procs["vehicle"].wait(timeout=120) == 0, (tmp_path / "vehicle.log").read_text()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
    out = Path(envs["vehicle"]["BEVSPLIT_VEHICLE_OUT"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] >= 8
    assert summary["delivered"] >= summary["frames"] - 2
    lines = [json.loads(x) for x in (out / "telemetry.jsonl").read_text().splitlines()]
    hybrid = [r for r in lines if r["config"] != "onboard" and not r["lost"]]
    assert hybrid and all(r["objects"] is not None for r in hybrid)
    # Every datagram was authenticated: the cloud refused none for want of a tag or key.
    cloud_log = (tmp_path / "cloud.log").read_text()
    assert "WARNING: no --hmac-keys" not in cloud_log
    vehicle_log = (tmp_path / "vehicle.log").read_text()
    assert "WARNING" not in vehicle_log
    # The other two nodes wrote their exit summaries where the file says.
    for name in ("CLOUD", "LINK"):
        path = Path(envs[name.lower()][f"BEVSPLIT_{name}_SUMMARY"])
        assert json.loads(path.read_text()), name
