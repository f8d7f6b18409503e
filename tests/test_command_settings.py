"""The commands whose options moved to settings models (``@node_command``): each flag is also an
environment variable, a bad value from either is one line and exit code 2, and a variable under
a longer prefix of another command (``BEVSPLIT_PROFILE_SHOW_*`` under ``BEVSPLIT_PROFILE_``)
belongs to that command, not to the shorter one."""

from __future__ import annotations

import json
import threading

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.world_settings import ShowSettings, WorldSettings
from common.cli.node import StatusSettings
from common.cli.options import nested_prefixes, unknown_environment
from common.net.status import StatusResponder

runner = CliRunner()


def one_line(args: list[str], env: dict[str, str] | None = None, code: int = 2) -> str:
    result = runner.invoke(app, args, env=env)
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


# ----------------------------------------------------------------------------- nested prefixes


def test_a_longer_prefix_is_the_other_commands():
    assert nested_prefixes(WorldSettings) == ("BEVSPLIT_WORLD_SHOW_",)
    assert nested_prefixes(ShowSettings) == ()
    environ = {"BEVSPLIT_WORLD_SHOW_SAMPLE": "3", "BEVSPLIT_WORLD_SHOWS": "1", "PATH": "/"}
    (line,) = unknown_environment(WorldSettings, environ)
    assert line.startswith("unknown environment variable BEVSPLIT_WORLD_SHOWS")
    (line,) = unknown_environment(ShowSettings, {"BEVSPLIT_WORLD_SHOW_SAMPL": "3"})
    assert "did you mean BEVSPLIT_WORLD_SHOW_SAMPLE?" in line


# -------------------------------------------------------------------------------------- status


@pytest.mark.parametrize("node", ["vehicle", "cloud", "link"])
def test_status_takes_its_timeout_from_the_flag_or_the_variable(node):
    assert StatusSettings().timeout_s == 1.0
    line = one_line([node, "status", "tcp://127.0.0.1:1", "--timeout", "0"])
    assert line.startswith(f"{node} status: --timeout: Input should be greater than or equal")
    line = one_line([node, "status", "tcp://127.0.0.1:1"], env={"BEVSPLIT_STATUS_TIMEOUT_S": "x"})
    assert line.startswith(f"{node} status: BEVSPLIT_STATUS_TIMEOUT_S: ")
    line = one_line([node, "status", "tcp://127.0.0.1:1"], env={"BEVSPLIT_STATUS_TIMEOUT": "1"})
    assert "did you mean BEVSPLIT_STATUS_TIMEOUT_S?" in line


@pytest.mark.live
def test_status_asks_a_responder_and_waits_as_long_as_the_variable_says():
    counters = {"frames": 3}
    silent = StatusResponder("tcp://127.0.0.1:*", lambda: counters)
    try:  # nobody answers: the request gives up after the variable's 0.05 s, exit code 1
        line = one_line(
            ["cloud", "status", silent.url], env={"BEVSPLIT_STATUS_TIMEOUT_S": "0.05"}, code=1
        )
        assert line == f"cloud status: no status reply from {silent.url} within 0.05 s"
    finally:
        silent.close()
    responder = StatusResponder("tcp://127.0.0.1:*", lambda: counters)
    try:
        answering = threading.Thread(target=responder.handle, args=(5.0,))
        answering.start()
        result = runner.invoke(app, ["cloud", "status", responder.url, "--timeout", "5"])
        answering.join()
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout) == counters
    finally:
        responder.close()


# ------------------------------------------------------------------------------- the tools


@pytest.mark.parametrize(
    ("who", "args", "var", "value"),
    [
        (
            "keys generate",
            ["keys", "generate", "--out", "k.json"],
            "BEVSPLIT_KEYS_GENERATE_VEHICLES",
            "0",
        ),
        ("cpm decode", ["cpm", "decode", "x.uper"], "BEVSPLIT_CPM_DECODE_AS_JSON", "maybe"),
        ("export", ["export", "--out", "x.onnx"], "BEVSPLIT_EXPORT_SPLIT", "one"),
        ("score", ["score", "--data", "."], "BEVSPLIT_SCORE_THREADS", "0"),
        ("score", ["score", "--data", "."], "BEVSPLIT_SCORE_SAMPLES", "0"),
        ("trace synth", ["trace", "synth", "--out", "t.csv"], "BEVSPLIT_TRACE_SYNTH_MEAN", "fast"),
        ("trace stats", ["trace", "stats", "t.csv"], "BEVSPLIT_TRACE_STATS_INTERVAL", "1s"),
        ("trace list", ["trace", "list"], "BEVSPLIT_TRACE_LIST_AS_JSON", "maybe"),
        ("evaluate", ["evaluate"], "BEVSPLIT_EVALUATE_LAT_MAX", "[100, 'x']"),
        ("compare", ["compare", "run"], "BEVSPLIT_COMPARE_SEEDS", "many"),
    ],
)
def test_a_bad_variable_is_one_line_naming_it(who, args, var, value, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = one_line(args, env={var: value})
    assert line.startswith(f"{who}: {var}: "), line
    assert repr(value) in line


@pytest.mark.parametrize(
    ("args", "flags"),
    [
        (["keys", "generate"], ["--vehicles", "--out"]),
        (["cpm", "encode"], ["--detections", "--station-id", "--lat", "--lon", "--out"]),
        (["export"], ["--out"]),
        (["score"], ["--data"]),
        (["trace", "synth"], ["--out"]),
    ],
)
def test_a_missing_flag_is_one_line_naming_each(args, flags):
    line = one_line(args)
    assert line.startswith(" ".join(args) + ": ")
    for flag in flags:
        assert f"{flag}: Field required" in line


def test_keys_generate_takes_its_count_from_the_variable(tmp_path):
    out = tmp_path / "keys.json"
    result = runner.invoke(
        app, ["keys", "generate", "--out", str(out)], env={"BEVSPLIT_KEYS_GENERATE_VEHICLES": "3"}
    )
    assert result.exit_code == 0, result.output
    assert "keys of vehicles 1..3" in result.stdout
    assert len(json.loads(out.read_text())) == 3


def test_profile_show_reads_its_variable_and_profile_does_not_refuse_it(tmp_path):
    line = one_line(["profile", "show", "paper"], env={"BEVSPLIT_PROFILE_SHOW_PLOT": str(tmp_path)})
    assert "--plot" in line and str(tmp_path) in line


def test_trace_synth_and_convert_read_their_variables(tmp_path):
    src, dst = tmp_path / "t.csv", tmp_path / "u.csv"
    env = {"BEVSPLIT_TRACE_SYNTH_DURATION": "5", "BEVSPLIT_TRACE_SYNTH_INTERVAL": "0.5"}
    result = runner.invoke(app, ["trace", "synth", "--out", str(src)], env=env)
    assert result.exit_code == 0, result.output
    assert len(src.read_text().splitlines()) == 1 + 10  # the header, 5 s at 0.5 s
    for flag in ("--from", "--format"):  # the old spelling still works
        result = runner.invoke(app, ["trace", "convert", str(src), str(dst), flag, "csv"])
        assert result.exit_code == 0, result.output
        assert dst.read_text() == src.read_text()
        dst.unlink()
    line = one_line(
        ["trace", "convert", str(src), str(dst)], env={"BEVSPLIT_TRACE_CONVERT_FORMAT": "wav"}
    )
    assert "wav" in line and not dst.exists()


def test_compare_reads_its_variables_and_keeps_its_messages(tmp_path):
    line = one_line(["compare", str(tmp_path)], env={"BEVSPLIT_COMPARE_SEEDS": "0"})
    assert line == "compare: --seeds must be 1 to 1000, got 0"
    line = one_line(["compare", str(tmp_path), "--share-slack", "nan"])
    assert line == "compare: --share-slack must be 0 to 100 points, got nan"
    line = one_line(["compare", str(tmp_path)], env={"BEVSPLIT_COMPARE_SHARE_SLACK": "200"})
    assert line == "compare: --share-slack must be 0 to 100 points, got 200.0"
    line = one_line(["compare", str(tmp_path)], env={"BEVSPLIT_COMPARE_SEED": "1"})
    assert "did you mean BEVSPLIT_COMPARE_SEEDS?" in line


@pytest.mark.parametrize(
    ("args", "flag", "value"),
    [
        (["--image-size", "12"], "--image-size", "'12'"),
        (["--period-ms", "inf"], "--period-ms", "inf"),
    ],
)
def test_an_error_says_its_flag_and_value_once(args, flag, value, tmp_path):
    """A validator's message that names the flag and the value it got is not wrapped in them
    again (``--image-size: --image-size must be ... got '12' (got '12')``)."""
    command = ["world", "render"] if flag == "--image-size" else ["simulate"]
    got = runner.invoke(app, [*command, "--out", str(tmp_path / "x"), *args])
    line = got.output.strip()
    assert got.exit_code == 2 and len(line.splitlines()) == 1, got.output
    assert line.count(flag) == 1 and line.count(value) == 1, line
