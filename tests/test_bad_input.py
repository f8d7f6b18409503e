"""Bad input on the command line: one clear line on stderr, a non-zero exit, no traceback.

Each case runs the real ``bevsplit`` app (typer's runner) and checks that stderr is exactly one
line naming the path or the option, and that no exception escaped the command.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app

runner = CliRunner()


def fails_in_one_line(args: list[str], *names: str) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code not in (0, None), result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


@pytest.fixture
def detections(tmp_path) -> Path:
    path = tmp_path / "dets.json"
    box = dict(x=5.0, y=1.0, z=0.0, w=2.0, l=4.5, h=1.6, yaw=0.1, vx=1.0, vy=0.0, score=0.9)
    path.write_text(json.dumps([{**box, "label": "car"}]))
    return path


def encode_args(detections: Path, out: Path | str) -> list[str]:
    return ["cpm", "encode", "--detections", str(detections), "--station-id", "7",
            "--lat", "41.1", "--lon", "-8.6", "--heading", "90", "--out", str(out)]  # fmt: skip


# --------------------------------------------------------------------------------- cpm encode


def test_cpm_encode_into_a_directory(tmp_path, detections):
    line = fails_in_one_line(encode_args(detections, tmp_path), "--out", str(tmp_path))
    assert "is a directory" in line


def test_cpm_encode_under_a_regular_file(tmp_path, detections):
    plain = tmp_path / "plain"
    plain.write_text("x")
    out = plain / "sub" / "msg.uper"
    line = fails_in_one_line(encode_args(detections, out), "--out", str(out))
    assert f"{plain} is a file" in line
    assert plain.read_text() == "x"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder anyway")
def test_cpm_encode_into_a_read_only_folder(tmp_path, detections):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        line = fails_in_one_line(encode_args(detections, folder / "m.uper"), "--out", str(folder))
        assert "not writable" in line
    finally:
        folder.chmod(0o700)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("out", ["/proc/bevsplit-test.uper", "/proc/bevsplit-test/m.uper"])
def test_cpm_encode_where_nothing_can_be_created(detections, out):
    """/proc takes no new files, whoever asks (root included)."""
    fails_in_one_line(encode_args(detections, out), "--out", out)


def test_cpm_encode_still_writes_a_good_path(tmp_path, detections):
    out = tmp_path / "new" / "msg.uper"
    result = runner.invoke(app, encode_args(detections, out))
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 0


# -------------------------------------------------------------------------------------- trace


def test_trace_synth_into_a_directory(tmp_path):
    line = fails_in_one_line(["trace", "synth", "--out", str(tmp_path)], "--out", str(tmp_path))
    assert "is a directory" in line


def test_trace_synth_under_a_regular_file(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("x")
    fails_in_one_line(["trace", "synth", "--out", str(plain / "t.csv")], "--out", str(plain))


def test_trace_stats_of_a_directory(tmp_path):
    line = fails_in_one_line(["trace", "stats", str(tmp_path)], str(tmp_path))
    assert "directory" in line.lower()


def test_trace_convert_into_a_directory(tmp_path):
    src = tmp_path / "t.csv"
    assert (
        runner.invoke(app, ["trace", "synth", "--out", str(src), "--duration", "5"]).exit_code == 0
    )
    fails_in_one_line(["trace", "convert", str(src), str(tmp_path)], "DST", str(tmp_path))


# ------------------------------------------------------------------------------------ profile


def test_profile_show_of_a_binary_file(tmp_path):
    binary = tmp_path / "weights.json"
    binary.write_bytes(bytes(range(256)) * 8)
    line = fails_in_one_line(["profile", "show", str(binary)], str(binary))
    assert "not a text file" in line


def test_profile_show_plot_into_a_directory(tmp_path):
    fails_in_one_line(["profile", "show", "paper", "--plot", str(tmp_path)], "--plot")


# ------------------------------------------------------------------------------------- status


@pytest.mark.parametrize("node", ["vehicle", "cloud", "link"])
@pytest.mark.parametrize("url", ["notaurl", "tcp://no-port"])
def test_status_with_a_bad_url(node, url):
    line = fails_in_one_line([node, "status", url, "--timeout", "0.1"], url)
    assert line.startswith(f"{node} status: cannot connect")


# ----------------------------------------------------------------------------- node --summary


@pytest.mark.parametrize(("node", "command"), [("cloud", "serve"), ("link", "run")])
def test_node_summary_under_a_regular_file_fails_before_the_node_starts(
    node, command, tmp_path, monkeypatch
):
    module = importlib.import_module(f"{node}.cli")
    monkeypatch.setattr(module, "start_node", _must_not_start)
    plain = tmp_path / "plain"
    plain.write_text("x")
    summary = plain / "summary.json"
    args = [node, command, "--insecure", "--summary", str(summary)]
    fails_in_one_line(args, "--summary", str(plain))


def _must_not_start(*args, **kwargs):
    raise AssertionError("the node was started")
