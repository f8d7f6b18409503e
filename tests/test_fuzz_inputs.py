"""Every file a user hands over, fed garbage (issue #25): one line on stderr, exit 2, never a
traceback, never a hang.

The readers: run folders (``report``, ``compare``: summary.json and telemetry.jsonl), profiles
(``profile show``, ``simulate --profile``, ``vehicle run --profile``), key files (``cloud serve``,
``link run``, ``vehicle run`` ``--hmac-keys``, ``keys generate --keep``), detections (``cpm encode
--detections``), CPMs (``cpm decode``), traces (``trace stats``, ``simulate --trace``) and
checkpoints (``cloud serve --checkpoint``). The variants: garbage bytes, truncated JSON, JSON
nested 100,000 deep, valid JSON of the wrong type or with wrongly typed fields, NaN, a FIFO, a
character device, a folder.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app

runner = CliRunner()

VARIANTS: dict[str, bytes] = {
    "garbage": bytes(range(256)) * 4,
    "truncated": b'{"format": "bevsplit-profile", "version": 1, "configs": [{"split": 1, "prec',
    "deep": b"[" * 100_000,
    "deep_object": b'{"a":' * 50_000,
    "list": b"[1, 2, 3]",
    "wrong_types": b'{"format": 5, "configs": "x", "lat_max_ms": "soon", "accuracy": [1]}',
    "nan": b'{"lat_max_ms": NaN, "x": Infinity}',
    "empty": b"",
}
TELEMETRY_VARIANTS: dict[str, bytes] = {
    "garbage": bytes(range(256)) * 4,
    "truncated": b'{"seq": 1, "config": "split=2,fp16", "e2e_',
    "deep": b"[" * 100_000,
    "list": b"[1, 2]\n",
    "wrong_types": b'{"seq": "x", "config": 5, "e2e_ms": "fast", "lost": "no"}\n',
    "bad_config": b'{"seq": 1, "config": "split=x", "capture_time": 1.0}\n',
    "nan": b'{"seq": 1, "config": "split=2,fp16", "capture_time": 1.0, "e2e_ms": NaN}\n',
    "string_fields": b'{"seq": 1, "config": "onboard", "capture_time": "t", "e2e_ms": [1]}\n',
}


def _good_telemetry() -> bytes:
    row = {"seq": 1, "capture_time": 1.7e9, "config": "split=2,fp16", "mode": "hybrid",
           "bytes": 1000, "fragments": 1, "e2e_ms": 50.0, "lost": False, "violation": False,
           "late": False, "status": "ok", "predicted_ms": 40.0, "local_ms": 10.0}  # fmt: skip
    return (json.dumps(row) + "\n").encode()


def _run_folder(tmp: Path, summary: bytes | None = None, telemetry: bytes | None = None) -> Path:
    run = tmp / "run"
    run.mkdir(exist_ok=True)
    (run / "telemetry.jsonl").write_bytes(telemetry if telemetry is not None else _good_telemetry())
    good = {"frames": 1, "delivered": 1, "lat_max_ms": 100.0, "settings": {"period_ms": 100.0}}
    (run / "summary.json").write_bytes(
        summary if summary is not None else json.dumps(good).encode()
    )
    return run


def _file(tmp: Path, data: bytes, name: str = "input.json", mode: int = 0o600) -> Path:
    path = tmp / name
    path.write_bytes(data)
    path.chmod(mode)
    return path


def _keys(tmp: Path) -> Path:
    from common.wire.auth import generate_keys, write_key_file

    path = tmp / "good-keys.json"
    if not path.exists():
        write_key_file(path, generate_keys([1]))
    return path


#: reader -> a function of (tmp folder, the path of the bad file) giving the command line.
READERS: dict[str, Callable[[Path, Path], list[str]]] = {
    "profile show": lambda t, p: ["profile", "show", str(p)],
    "simulate --profile": lambda t, p: [
        "simulate",
        "--profile",
        str(p),
        "--duration",
        "1",
        "--out",
        str(t / "sim"),
    ],
    "simulate --trace": lambda t, p: [
        "simulate",
        "--trace",
        str(p),
        "--duration",
        "1",
        "--out",
        str(t / "sim"),
    ],
    "vehicle run --profile": lambda t, p: [
        "vehicle",
        "run",
        "--insecure",
        "--model",
        "test",
        "--profile",
        str(p),
        "--frames",
        "1",
        "--out",
        str(t / "v"),
    ],
    "vehicle run --hmac-keys": lambda t, p: [
        "vehicle",
        "run",
        "--model",
        "test",
        "--frames",
        "1",
        "--hmac-keys",
        str(p),
        "--out",
        str(t / "v"),
    ],
    "cloud serve --hmac-keys": lambda t, p: [
        "cloud",
        "serve",
        "--model",
        "test",
        "--listen",
        "udp://127.0.0.1:0",
        "--hmac-keys",
        str(p),
    ],
    "link run --hmac-keys": lambda t, p: [
        "link",
        "run",
        "--hmac-keys",
        str(p),
        "--vehicle-listen",
        "udp://127.0.0.1:0",
        "--cloud",
        "udp://127.0.0.1:9",
    ],
    "keys generate --keep": lambda t, p: [
        "keys",
        "generate",
        "--vehicles",
        "1",
        "--out",
        str(p),
        "--keep",
    ],
    "cpm encode --detections": lambda t, p: [
        "cpm",
        "encode",
        "--detections",
        str(p),
        "--station-id",
        "7",
        "--lat",
        "41.1",
        "--lon",
        "-8.6",
        "--heading",
        "90",
        "--out",
        str(t / "m.uper"),
    ],
    "cpm decode": lambda t, p: ["cpm", "decode", str(p)],
    "evaluate --profile": lambda t, p: [
        "evaluate",
        "--profile",
        str(p),
        "--no-plots",
        "--out",
        str(t / "e"),
    ],
    "evaluate --trace": lambda t, p: [
        "evaluate",
        "--trace",
        str(p),
        "--no-plots",
        "--out",
        str(t / "e"),
    ],
    "trace convert": lambda t, p: ["trace", "convert", str(p), str(t / "out.csv")],
    "vehicle run --hmac-key-file": lambda t, p: [
        "vehicle",
        "run",
        "--model",
        "test",
        "--frames",
        "1",
        "--hmac-key-file",
        str(p),
        "--out",
        str(t / "v"),
    ],
    "cloud serve --replay-state": lambda t, p: [
        "cloud",
        "serve",
        "--model",
        "test",
        "--listen",
        "udp://127.0.0.1:0",
        "--hmac-keys",
        str(_keys(t)),
        "--replay-state",
        str(p),
    ],
    "trace stats": lambda t, p: ["trace", "stats", str(p)],
    "cloud serve --checkpoint": lambda t, p: [
        "cloud",
        "serve",
        "--insecure",
        "--model",
        "test",
        "--listen",
        "udp://127.0.0.1:0",
        "--checkpoint",
        str(p),
    ],
}


class _Hang(Exception):
    pass


def one_line_exit_2(args: list[str], timeout_s: int = 60) -> str:
    """Run the command (at most ``timeout_s``: a FIFO must not hang it); one line, exit 2."""

    def alarm(*_):
        raise _Hang(f"{args} hung")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(timeout_s)
    try:
        result = runner.invoke(app, args)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert not isinstance(result.exception, _Hang), f"{args}: hung"
    assert result.exit_code == 2, (args, result.exit_code, result.output[-2000:])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, (args, result.stderr[-2000:])
    assert len(lines[0]) < 600, lines[0]
    return lines[0]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("reader", sorted(READERS))
def test_every_reader_refuses_every_bad_file_in_one_line(tmp_path, reader, variant):
    path = _file(tmp_path, VARIANTS[variant])
    one_line_exit_2(READERS[reader](tmp_path, path))


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
@pytest.mark.parametrize("reader", sorted(READERS))
def test_a_fifo_a_device_or_a_folder_is_one_line_not_a_hang(tmp_path, reader, kind):
    if kind == "fifo":
        path = tmp_path / "fifo.json"
        os.mkfifo(path, 0o600)
    elif kind == "device":
        path = Path("/dev/zero")  # endless: read whole, it would fill the memory
    else:
        path = tmp_path / "folder.json"
        path.mkdir()
    if reader == "keys generate --keep" and kind == "device":
        pytest.skip("--keep on a device: check_output refuses writing there first")
    one_line_exit_2(READERS[reader](tmp_path, path), timeout_s=30)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("command", ["report", "compare"])
def test_a_run_folder_with_a_bad_summary_is_one_line(tmp_path, command, variant):
    run = _run_folder(tmp_path, summary=VARIANTS[variant])
    one_line_exit_2([command, str(run)])


@pytest.mark.parametrize("variant", sorted(TELEMETRY_VARIANTS))
@pytest.mark.parametrize("command", ["report", "compare"])
def test_a_run_folder_with_bad_telemetry_is_one_line(tmp_path, command, variant):
    run = _run_folder(tmp_path, telemetry=TELEMETRY_VARIANTS[variant])
    one_line_exit_2([command, str(run)])


def test_a_good_run_folder_still_reports(tmp_path):
    run = _run_folder(tmp_path)
    result = runner.invoke(app, ["report", str(run)])
    assert result.exit_code == 0, result.output


def test_simulate_checks_a_static_split_like_the_vehicle(tmp_path):
    """``simulate --mode static --split 99`` used to exit 0 with every frame lost."""
    line = one_line_exit_2(["simulate", "--mode", "static", "--split", "99", "--precision",
                            "fp16", "--duration", "1", "--out", str(tmp_path / "s")])  # fmt: skip
    assert "--split 99" in line


def test_a_key_file_readable_by_others_is_refused(tmp_path):
    from common.wire.auth import generate_keys, key_file_text

    path = _file(tmp_path, key_file_text(generate_keys([1])).encode(), "keys.json", 0o644)
    line = one_line_exit_2(READERS["cloud serve --hmac-keys"](tmp_path, path))
    assert "chmod 600" in line and "0644" in line


def test_keys_generate_force_does_not_follow_a_symlink(tmp_path):
    target = tmp_path / "precious"
    target.write_text("keep me")
    link = tmp_path / "keys.json"
    link.symlink_to(target)
    line = one_line_exit_2(["keys", "generate", "--vehicles", "1", "--out", str(link), "--force"])
    assert "symbolic link" in line and target.read_text() == "keep me"


def test_no_keys_is_one_line_naming_keys_generate_and_insecure(tmp_path):
    for args in (["cloud", "serve"], ["link", "run"], ["vehicle", "run", "--out", str(tmp_path)]):
        line = one_line_exit_2(args)
        assert "bevsplit keys generate" in line and "--insecure" in line
