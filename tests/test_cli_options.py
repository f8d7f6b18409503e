"""The node commands are generated from the settings: every field has a flag whose help names the
variable pydantic really reads, with the field's default; that variable works, the flag wins over
it, an unknown variable is refused, and a bad value is one line naming where it came from.

Everything loops over ``model_fields``, so a new field is covered without a new test. No node is
started: the real apps are only asked for their help or fail before building a node (and
``start_node`` is replaced to prove it); parsing is checked on a command generated the same way
whose body only records the settings.
"""

from __future__ import annotations

import os
import re
import typing
from pathlib import Path
from typing import Any

import pytest
import typer
from pydantic_settings import BaseSettings
from typer.testing import CliRunner

import cloud.cli
import link.cli
import vehicle.cli
from bevsplit.cli import app as bevsplit_app
from cloud.settings import CloudSettings
from common.cli.options import (
    SettingsError,
    node_command,
    node_options,
    settings_from_cli,
    unknown_environment,
)
from link.settings import LinkSettings
from vehicle.settings import VehicleSettings

runner = CliRunner()

# (node, settings, node app module, command name)
NODES = [
    ("vehicle", VehicleSettings, vehicle.cli, "run"),
    ("cloud", CloudSettings, cloud.cli, "serve"),
    ("link", LinkSettings, link.cli, "run"),
]
IDS = [n[0] for n in NODES]

# Other fields set beside the one under test, so that the model validators accept any one value
# of it (static mode needs a split, the oracle a trace, zmq+udp a reply address, ...).
COMPANIONS: dict[str, dict[str, Any]] = {  # insecure: a node needs keys or --insecure to start
    "vehicle": {
        "split": 2,
        "trace": Path("up.csv"),
        "listen": "udp://127.0.0.1:9",
        "insecure": True,
    },
    "cloud": {"insecure": True},
    "link": {"insecure": True},
}


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch):
    for key in list(os.environ):
        if key.upper().startswith("BEVSPLIT_"):
            monkeypatch.delenv(key)


def env_name(node: str, field: str) -> str:
    """The variable's name as the issue states it, independently of the mechanism."""
    return f"BEVSPLIT_{node.upper()}_{field.upper()}"


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def _bare(annotation: Any) -> Any:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, type(int | None)) and len(args) == 1:
        return args[0]
    return annotation


def candidates(info) -> list[Any]:
    """Values of a field's type other than its default, in order of preference."""
    t, d = _bare(info.annotation), info.default
    if t is bool:
        return [not d]
    if typing.get_origin(t) is typing.Literal:
        return [c for c in typing.get_args(t) if c != d]
    if t is int:
        return [v for v in ([d + 1, d + 2] if d is not None else [3, 2, 1, 300, 1000]) if v != d]
    if t is float:
        base = [d + 1, d + 2, d / 2, d / 4] if d else [2.5, 1.5, 0.5, 0.25]
        return [v for v in base if v != d]
    if t is Path:
        return [Path("some/where"), Path("else/where")]
    if t is str:
        # endpoints, hex keys, model names, devices
        return ["udp://127.0.0.1:7", "udp://127.0.0.1:8", "ab" * 16, "cd" * 16, "tiny", "small",
                "cuda", "cuda:1"]  # fmt: skip
    raise AssertionError(f"no sample values for {t!r}: extend the test")


def valid_values(node: str, cls: type[BaseSettings], field: str) -> list[Any]:
    """Candidates the settings accept for ``field`` (passed as an argument, not by the CLI)."""
    out = []
    base = {k: v for k, v in COMPANIONS[node].items() if k != field}
    for value in candidates(cls.model_fields[field]):
        try:
            got = getattr(cls(**base, **{field: value}), field)
        except ValueError:
            continue
        if got == value:
            out.append(value)
    return out


def as_env(value: Any) -> str:
    return ("true" if value else "false") if isinstance(value, bool) else str(value)


def as_args(field: str, value: Any, flag: str | None = None) -> list[str]:
    flag = flag or flag_name(field)
    if isinstance(value, bool):
        return [flag if value else f"--no-{flag[2:]}"]
    return [flag, str(value)]


def companion_args(node: str, field: str) -> list[str]:
    return [a for k, v in COMPANIONS[node].items() if k != field for a in as_args(k, v)]


def recorder(cls: type[BaseSettings], node: str) -> tuple[typer.Typer, list[BaseSettings]]:
    """A typer app whose command is generated like the node's but only records its settings."""
    seen: list[BaseSettings] = []
    app = typer.Typer()

    @app.command()
    @node_command(cls, node)
    def run(settings) -> None:
        seen.append(settings)

    return app, seen


def node_click_command(module, command: str):
    return typer.main.get_command(module.app).commands[command]


def fields_of(cls):
    return list(cls.model_fields)


# ------------------------------------------------------------------------------- flags and help


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_every_field_has_its_flag_and_a_description(node, cls, module, command):
    params = {p.name: p for p in node_click_command(module, command).params}
    for field, info in cls.model_fields.items():
        assert field in params, f"{node}: no flag for {field}"
        assert flag_name(field) in params[field].opts, params[field].opts
        assert info.description, f"{node}: {field} has no description"
        if _bare(info.annotation) is bool:
            assert params[field].secondary_opts == [f"--no-{flag_name(field)[2:]}"]


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_help_names_the_variable_and_the_default(node, cls, module, command):
    cmd = node_click_command(module, command)
    ctx = typer.Context(cmd)
    params = {p.name: p for p in cmd.params}
    for field, info in cls.model_fields.items():
        _, text = params[field].get_help_record(ctx)
        assert env_name(node, field) in text, (field, text)
        assert info.description.rstrip(".") in text
        assert params[field].default == info.default
        shown = re.search(r"\[default: ([^\]]*)\]", text)
        if info.default is None:
            assert shown is None, text
        elif isinstance(info.default, bool):
            want = flag_name(field)[2:]
            assert shown and shown.group(1) == (want if info.default else f"no-{want}"), text
        else:
            assert shown and shown.group(1) == str(info.default), text
    # And the help a user sees: every variable, whole (wide enough not to wrap).
    result = runner.invoke(bevsplit_app, [node, command, "--help"], env={"COLUMNS": "400"})
    assert result.exit_code == 0
    for field in cls.model_fields:
        assert env_name(node, field) in result.output, field
        assert flag_name(field) in result.output, field


def test_help_names_no_variable_that_does_not_exist():
    """The drift of the issue: help naming BEVSPLIT_LINK_DURATION while pydantic reads _S."""
    for node, cls, _, command in NODES:
        result = runner.invoke(bevsplit_app, [node, command, "--help"], env={"COLUMNS": "400"})
        named = set(re.findall(rf"BEVSPLIT_{node.upper()}_[A-Z0-9_]*[A-Z0-9]", result.output))
        assert named == {env_name(node, f) for f in cls.model_fields}, named ^ {
            env_name(node, f) for f in cls.model_fields
        }


# --------------------------------------------------------------------- environment and flags


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_the_named_variable_sets_the_field(node, cls, module, command, monkeypatch):
    for field in fields_of(cls):
        values = valid_values(node, cls, field)
        assert values, f"{node}.{field}: no valid sample value"
        base = {k: v for k, v in COMPANIONS[node].items() if k != field}
        monkeypatch.setenv(env_name(node, field), as_env(values[0]))
        got = settings_from_cli(cls, base)
        assert getattr(got, field) == values[0], field
        monkeypatch.delenv(env_name(node, field))


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_the_flag_wins_over_the_variable(node, cls, module, command, monkeypatch):
    app, seen = recorder(cls, node)
    for field, info in cls.model_fields.items():
        if field == "insecure":  # its flag's False needs keys: covered by the keys' own tests
            continue
        values = valid_values(node, cls, field)
        env_value = values[0]
        flag_value = info.default if info.default is not None else values[1]
        monkeypatch.setenv(env_name(node, field), as_env(env_value))
        args = companion_args(node, field) + as_args(field, flag_value)
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (field, result.output)
        assert getattr(seen[-1], field) == flag_value, field
        # Without the flag, the variable holds.
        result = runner.invoke(app, companion_args(node, field))
        assert result.exit_code == 0, (field, result.output)
        assert getattr(seen[-1], field) == env_value, field
        monkeypatch.delenv(env_name(node, field))


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_unset_flags_leave_the_defaults(node, cls, module, command):
    app, seen = recorder(cls, node)
    result = runner.invoke(app, companion_args(node, ""))
    assert result.exit_code == 0, result.output
    expected = cls(**COMPANIONS[node])
    assert seen[-1] == expected


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_alias_flags_set_their_field(node, cls, module, command):
    app, seen = recorder(cls, node)
    for opt in node_options(cls):
        for alias in opt.flags[1:]:
            value = valid_values(node, cls, opt.field)[0]
            result = runner.invoke(app, companion_args(node, opt.field) + as_args("", value, alias))
            assert result.exit_code == 0, (alias, result.output)
            assert getattr(seen[-1], opt.field) == value


def test_todays_flag_spellings_still_work():
    """The spellings the demo, the README and the compose file use."""
    spellings = {
        VehicleSettings: {"--duration": "duration_s"},
        CloudSettings: {"--duration": "duration_s", "--frame-timeout": "frame_timeout_s"},
        LinkSettings: {"--duration": "duration_s", "--report-interval": "report_interval_s"},
    }
    for cls, flags in spellings.items():
        by_flag = {f: o.field for o in node_options(cls) for f in o.flags}
        for flag, field in flags.items():
            assert by_flag[flag] == field


# ------------------------------------------------------------------------ unknown variables


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_unknown_variables_are_reported_with_the_closest_name(node, cls, module, command):
    # The drifted spellings of the issue: each alias flag read as a variable name.
    typos = {
        f"BEVSPLIT_{node.upper()}_{alias[2:].replace('-', '_').upper()}": env_name(node, o.field)
        for o in node_options(cls)
        for alias in o.flags[1:]
    }
    typos[f"BEVSPLIT_{node.upper()}_ZZZ_NOTHING_LIKE_IT"] = None
    environ = {**typos, env_name(node, fields_of(cls)[0]): "x", "BEVSPLIT_OTHER": "1", "PATH": "/"}
    lines = unknown_environment(cls, environ)
    assert len(lines) == len(typos)
    for typo, meant in typos.items():
        (line,) = [x for x in lines if typo in x.split()]
        assert (f"did you mean {meant}?" in line) if meant else ("did you mean" not in line)


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_the_node_refuses_to_start_with_an_unknown_variable(
    node, cls, module, command, monkeypatch
):
    monkeypatch.setattr(module, "start_node", _must_not_start)
    typo = f"BEVSPLIT_{node.upper()}_DURATION"
    monkeypatch.setenv(typo, "3")
    result = runner.invoke(bevsplit_app, [node, command])
    assert result.exit_code == 2
    assert result.stderr.strip() == (
        f"{node}: unknown environment variable {typo} "
        f"(did you mean {env_name(node, 'duration_s')}?)"
    )
    assert not isinstance(result.exception, AssertionError)


def test_a_lowercase_variable_counts_as_pydantic_reads_it(monkeypatch):
    monkeypatch.setenv("bevsplit_cloud_queue_depth", "3")
    assert unknown_environment(CloudSettings, {"bevsplit_cloud_queue_depth": "3"}) == []
    assert settings_from_cli(CloudSettings, {"insecure": True}).queue_depth == 3
    monkeypatch.setenv("bevsplit_cloud_queue_dept", "3")
    with pytest.raises(SettingsError) as err:
        settings_from_cli(CloudSettings, {"insecure": True})
    assert err.value.problems == (
        "unknown environment variable bevsplit_cloud_queue_dept "
        "(did you mean BEVSPLIT_CLOUD_QUEUE_DEPTH?)",
    )


def _must_not_start(*args, **kwargs):
    raise AssertionError("the node was started")


# -------------------------------------------------------------------------------- bad values


def _below_bound(info) -> Any | None:
    """A value under the field's lower bound, if it has one."""
    for m in info.metadata:
        if getattr(m, "gt", None) is not None:
            return m.gt
        if getattr(m, "ge", None) is not None:
            return m.ge - 1
    return None


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_a_bad_value_names_the_flag_or_the_variable(node, cls, module, command, monkeypatch):
    app, seen = recorder(cls, node)
    bounded = [(f, _below_bound(i)) for f, i in cls.model_fields.items()]
    bounded = [(f, v) for f, v in bounded if v is not None]
    assert bounded
    for field, bad in bounded:
        result = runner.invoke(app, [*companion_args(node, field), flag_name(field), str(bad)])
        assert result.exit_code == 2, field
        line = result.stderr.strip()
        assert "\n" not in line and "Traceback" not in result.output
        assert line.startswith(f"{node}: {flag_name(field)}: Input should be greater than"), line

        monkeypatch.setenv(env_name(node, field), str(bad))
        result = runner.invoke(app, companion_args(node, field))
        assert result.exit_code == 2, field
        line = result.stderr.strip()
        assert line.startswith(f"{node}: {env_name(node, field)}: Input should be greater"), line
        monkeypatch.delenv(env_name(node, field))
    assert seen == []


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_the_real_command_reports_a_bad_value_in_one_line(node, cls, module, command, monkeypatch):
    monkeypatch.setattr(module, "start_node", _must_not_start)
    field, bad = next(
        (f, _below_bound(i)) for f, i in cls.model_fields.items() if _below_bound(i) is not None
    )
    result = runner.invoke(bevsplit_app, [node, command, flag_name(field), str(bad)])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1
    assert result.stderr.startswith(f"{node}: {flag_name(field)}: ")
    assert not isinstance(result.exception, AssertionError)


def test_an_unparsable_variable_and_a_rule_across_fields_are_one_line_each(monkeypatch):
    monkeypatch.setenv("BEVSPLIT_VEHICLE_PERIOD_MS", "soon")
    with pytest.raises(SettingsError) as err:
        settings_from_cli(VehicleSettings, {"lat_max_ms": 0.0})
    (line,) = err.value.problems
    assert line.startswith("BEVSPLIT_VEHICLE_PERIOD_MS: Input should be a valid number")
    assert "; --lat-max-ms: Input should be greater than 0 (got 0.0)" in line
    monkeypatch.delenv("BEVSPLIT_VEHICLE_PERIOD_MS")
    with pytest.raises(SettingsError) as err:
        settings_from_cli(VehicleSettings, {"mode": "static"})
    assert err.value.problems == ("static mode needs --split",)


def test_a_long_bad_value_is_quoted_bounded(monkeypatch):
    monkeypatch.setenv("BEVSPLIT_CLOUD_QUEUE_DEPTH", "9" * 10_000 + "x")
    with pytest.raises(SettingsError) as err:
        settings_from_cli(CloudSettings, {})
    assert len(str(err.value)) < 200


# ------------------------------------------------------------------------------------ version


@pytest.mark.parametrize("flag", ["--version", "-V"])
def test_version(flag):
    from importlib.metadata import version

    result = runner.invoke(bevsplit_app, [flag])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"bevsplit {version('bevsplit')}"


def test_the_compose_file_names_only_variables_that_exist():
    """The nodes now refuse unknown variables, so a typo in docker-compose.yml stops a service."""
    yaml = pytest.importorskip("yaml")
    services = yaml.safe_load((Path(__file__).parents[1] / "docker-compose.yml").read_text())
    by_node = {node: cls for node, cls, _, _ in NODES}
    for name, svc in services["services"].items():
        environ = {k: str(v) for k, v in svc["environment"].items()}
        assert unknown_environment(by_node[name], environ) == [], name
