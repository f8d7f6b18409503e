"""The commands whose options moved to settings models (``@node_command``): each flag is also an
environment variable, a bad value from either is one line and exit code 2, and a variable under
a longer prefix of another command (``BEVSPLIT_PROFILE_SHOW_*`` under ``BEVSPLIT_PROFILE_``)
belongs to that command, not to the shorter one."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.world_settings import ShowSettings, WorldSettings
from common.cli.node import StatusSettings
from common.cli.options import nested_prefixes, unknown_environment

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
