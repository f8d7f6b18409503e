"""Settings validated at start (issue 11, item 6): a value that would break a node later is refused
before the node exists, in one line naming the option, with a non-zero exit.

- **Finite.** Every float field of every node's settings refuses ``inf``, ``-inf`` and ``nan``,
  as an argument, a flag and a variable (fields found by looping over ``model_fields``, so a new
  field is covered without a new test).
- **Bounded.** A field with an upper bound states it in its description, refuses a value above
  it, and the cores accept the largest value the settings do (the reassembler's uint32 frame
  length, the protocols' configs, the link's relay).
- **The findings**, through the real CLI (``bevsplit.cli.app``, the node never started):
  ``cloud serve --max-frame-mb 5000`` or ``inf``; ``vehicle run --period-ms inf``;
  ``--lat-max-ms inf --frames 2``; ``--mode static --split 999``.
- **The model.** A split outside the model's blocks and a profile entry the model does not have
  are refused by :mod:`vehicle.checks`; the shipped profiles fit their own models.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import typing
from pathlib import Path
from typing import Any

import pytest
import typer
from pydantic import ValidationError
from pydantic_settings import BaseSettings
from typer.testing import CliRunner

import cloud.cli
import link.cli
import vehicle.cli
import vehicle.node
from bevsplit.cli import app as bevsplit_app
from cloud.protocol import CloudProtocolConfig
from cloud.settings import MAX_FRAME_MB, CloudSettings
from common.adaptation.bandwidth import make_estimator
from common.adaptation.profile import ProfileError, load_profile
from common.cli.node import start_node
from common.cli.options import node_command
from common.perception.model.configs import CONFIGS, get_config
from common.wire.fragments import MAX_FRAME_BYTES
from link.relay import RelayConfig
from link.settings import LinkSettings
from vehicle.checks import check_against_model, check_profile, check_split, model_config
from vehicle.events import ComputeFrame
from vehicle.protocol import VehicleProtocol, VehicleProtocolConfig
from vehicle.settings import VehicleSettings
from vehicle.sources import resolve_profile

runner = CliRunner()

NODES = [
    ("vehicle", VehicleSettings, vehicle.cli, "run"),
    ("cloud", CloudSettings, cloud.cli, "serve"),
    ("link", LinkSettings, link.cli, "run"),
]
IDS = [n[0] for n in NODES]
NON_FINITE = [math.inf, -math.inf, math.nan]


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch):
    for key in list(os.environ):
        if key.upper().startswith("BEVSPLIT_"):
            monkeypatch.delenv(key)


def _must_not_start(*args, **kwargs):
    raise AssertionError("the node was started")


@pytest.fixture
def no_start(monkeypatch):
    """The real node apps, with their node factories replaced: a test that starts one fails."""
    for _, _, module, _ in NODES:
        monkeypatch.setattr(module, "start_node", _must_not_start)


def flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def _bare(annotation: Any) -> Any:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    return args[0] if len(args) == 1 else annotation


def float_fields(cls: type[BaseSettings]) -> list[str]:
    return [f for f, i in cls.model_fields.items() if _bare(i.annotation) is float]


def _bound(info, *names: str) -> float | None:
    for m in info.metadata:
        for name in names:
            if getattr(m, name, None) is not None:
                return getattr(m, name)
    return None


def bounded_fields(cls: type[BaseSettings]) -> list[tuple[str, Any, bool]]:
    """(field, upper bound, inclusive) of every field with an upper bound."""
    out = []
    for f, info in cls.model_fields.items():
        le, lt = _bound(info, "le"), _bound(info, "lt")
        if le is not None or lt is not None:
            out.append((f, le if le is not None else lt, le is not None))
    return out


@pytest.fixture(autouse=True)
def _insecure(monkeypatch):
    """These tests are about the other settings: the nodes run without keys (``--insecure``,
    through its environment variables; tests/test_keys_by_default.py tests the keys' rule)."""
    for node in ("VEHICLE", "CLOUD", "LINK"):
        monkeypatch.setenv(f"BEVSPLIT_{node}_INSECURE", "1")


def recorder(cls: type[BaseSettings], node: str) -> tuple[typer.Typer, list[BaseSettings]]:
    """A command generated like the node's whose body only records the settings."""
    seen: list[BaseSettings] = []
    app = typer.Typer()

    @app.command()
    @node_command(cls, node)
    def run(settings) -> None:
        seen.append(settings)

    return app, seen


def one_line(result) -> str:
    """The command failed with exit code 2 and one line on stderr, no traceback."""
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert "Traceback" not in result.output
    assert not isinstance(result.exception, AssertionError)  # not the node started
    assert result.stderr.count("\n") == 1, result.stderr
    return result.stderr.strip()


# ------------------------------------------------------------------------------------- finite


def test_every_node_has_float_settings_to_check():
    for _, cls, _, _ in NODES:
        assert len(float_fields(cls)) >= 4, cls


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
@pytest.mark.parametrize("bad", NON_FINITE, ids=["inf", "-inf", "nan"])
def test_every_float_field_refuses_non_finite_values(node, cls, module, command, bad):
    for field in float_fields(cls):
        with pytest.raises(ValidationError) as err:
            cls(**{field: bad})
        locs = [e["loc"] for e in err.value.errors()]
        assert (field,) in locs, (field, locs)


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
@pytest.mark.parametrize("text", ["inf", "-inf", "nan", "Infinity", "NaN"])
def test_every_float_flag_and_variable_refuses_non_finite_values(
    node, cls, module, command, text, monkeypatch
):
    app, seen = recorder(cls, node)
    for field in float_fields(cls):
        line = one_line(runner.invoke(app, [flag(field), text]))
        assert line.startswith(f"{node}: {flag(field)}: Input should be a finite number"), line
        env = f"BEVSPLIT_{node.upper()}_{field.upper()}"
        monkeypatch.setenv(env, text)
        line = one_line(runner.invoke(app, []))
        assert line.startswith(f"{node}: {env}: Input should be a finite number"), line
        monkeypatch.delenv(env)
    assert seen == []


# ------------------------------------------------------------------------------------ bounded


@pytest.mark.parametrize(("node", "cls", "module", "command"), NODES, ids=IDS)
def test_an_upper_bound_is_stated_and_enforced(node, cls, module, command):
    bounded = bounded_fields(cls)
    assert bounded
    for field, top, inclusive in bounded:
        info = cls.model_fields[field]
        stated = ("at most", "below", "uint32", f"{top:g}")
        assert any(x in info.description for x in stated), (field, info.description)
        above = top + 1 if isinstance(top, int) else math.nextafter(top, math.inf)
        with pytest.raises(ValidationError):
            cls(**{field: above})
        if not inclusive:
            top = _just_below(top)
        if field == "max_frame_mb":  # the buffer holds at least one frame
            cls(**{field: top, "vehicle_buffer_mb": top})
        else:
            assert getattr(cls(**{field: top}), field) == top


def _just_below(top: Any) -> Any:
    return top - 1 if isinstance(top, int) else math.nextafter(top, 0.0)


def _largest(cls: type[BaseSettings], **extra: Any) -> BaseSettings:
    values = {}
    for field, top, inclusive in bounded_fields(cls):
        values[field] = top if inclusive else _just_below(top)
    return cls(**{**values, **extra})


def test_the_largest_frame_limit_fits_the_reassemblers_uint32():
    """The real limit of --max-frame-mb: the frame length is a uint32 (MAX_FRAME_BYTES); the
    largest accepted value still builds the cloud's reassembler, 4096 MiB does not."""
    assert MAX_FRAME_MB * (1 << 20) == MAX_FRAME_BYTES + 1
    top = math.nextafter(MAX_FRAME_MB, 0.0)
    s = CloudSettings(max_frame_mb=top, vehicle_buffer_mb=top)
    cfg = CloudProtocolConfig.from_settings(s)
    assert cfg.reassembly.max_frame_bytes == MAX_FRAME_BYTES
    with pytest.raises(ValidationError, match="max_frame_mb"):
        CloudSettings(max_frame_mb=MAX_FRAME_MB, vehicle_buffer_mb=2 * MAX_FRAME_MB)


def test_the_cores_accept_the_largest_settings():
    cloud = _largest(CloudSettings)
    assert CloudProtocolConfig.from_settings(cloud).reassembly.max_frame_bytes == MAX_FRAME_BYTES
    relay = RelayConfig.from_settings(_largest(LinkSettings))
    assert relay.max_vehicles == _bound(LinkSettings.model_fields["max_peers"], "le")
    s = _largest(VehicleSettings, mode="static", split=3)
    VehicleProtocolConfig.from_settings(s, first_seq=0)


def _run_without_a_cloud(s: VehicleSettings, max_steps: int = 1000) -> float:
    """Drive the vehicle's protocol with nothing answering; the time it is done."""
    est = make_estimator(s.estimator, prior=s.prior_mbps)
    p = VehicleProtocol(
        VehicleProtocolConfig.from_settings(s, first_seq=0), load_profile("paper"), est
    )
    now = 0.0
    p.start(now)
    for _ in range(max_steps):
        while (ev := p.next_event()) is not None:
            if isinstance(ev, ComputeFrame) and ev.onboard:
                p.onboard_done(ev.seq, {}, 0, (), now)
            elif isinstance(ev, ComputeFrame):
                p.frame_encoded(ev.seq, b"x" * 3000, {}, now)
        while p.datagrams_to_send(now):  # lost: nobody listens
            pass
        if p.done:
            return now
        t = p.get_timer()
        assert t is not None and math.isfinite(t), t
        now = max(now, t)
        p.handle_timer(now)
    raise AssertionError("the protocol never finished")


def test_two_frames_without_a_cloud_end_at_the_largest_period_and_bound():
    """--lat-max-ms inf with no cloud never ended, even with --frames 2; at the largest accepted
    period and bound, the run ends by two periods plus two bounds (deadline and linger)."""
    top = {f: t for f, t, _ in bounded_fields(VehicleSettings)}
    s = VehicleSettings(
        period_ms=top["period_ms"], lat_max_ms=top["lat_max_ms"], frames=2, mode="static", split=3
    )
    ended = _run_without_a_cloud(s)
    assert ended <= (top["period_ms"] + 2 * top["lat_max_ms"]) / 1e3


def test_a_tiny_pacing_rate_is_refused_but_zero_is_no_pacing():
    assert VehicleSettings(send_rate_mbps=0).send_rate_mbps == 0
    assert VehicleSettings(send_rate_mbps=0.001).send_rate_mbps == 0.001
    app, seen = recorder(VehicleSettings, "vehicle")
    line = one_line(runner.invoke(app, ["--send-rate-mbps", "1e-310"]))
    assert line.startswith("vehicle: --send-rate-mbps: 0 (no pacing) or at least 0.001"), line
    assert seen == []


def test_numpy_seeds_and_torch_threads_are_bounded():
    for cls in (VehicleSettings, LinkSettings):
        with pytest.raises(ValidationError, match="seed"):
            cls(seed=-1)
    for cls in (VehicleSettings, CloudSettings):
        with pytest.raises(ValidationError, match="threads"):
            cls(threads=10**6)  # torch.set_num_threads(10**6) crashes the process


def test_a_cpm_size_limit_too_small_for_one_object_is_refused():
    with pytest.raises(ValidationError, match="cpm_max_bytes"):
        CloudSettings(cpm_max_bytes=100)  # the encoder needs about 120 for one object
    assert CloudSettings(cpm_max_bytes=256).cpm_max_bytes == 256


# ------------------------------------------------------------------- the findings, by the CLI


def test_cloud_max_frame_mb_5000_is_one_line(no_start):
    for args in (
        ["--max-frame-mb", "5000"],
        ["--max-frame-mb", "5000", "--vehicle-buffer-mb", "6000"],
        ["--max-frame-mb", "4096", "--vehicle-buffer-mb", "8192"],
    ):
        line = one_line(runner.invoke(bevsplit_app, ["cloud", "serve", *args]))
        assert line.startswith("cloud: --max-frame-mb: Input should be less than 4096"), line


@pytest.mark.parametrize("text", ["inf", "nan"])
def test_cloud_max_frame_mb_inf_is_one_line(no_start, text):
    args = ["cloud", "serve", "--max-frame-mb", text, "--vehicle-buffer-mb", text]
    line = one_line(runner.invoke(bevsplit_app, args))
    assert line.startswith("cloud: --max-frame-mb: Input should be a finite number"), line
    assert "--vehicle-buffer-mb: Input should be a finite number" in line


def test_vehicle_period_inf_is_one_line(no_start):
    line = one_line(runner.invoke(bevsplit_app, ["vehicle", "run", "--period-ms", "inf"]))
    assert line == "vehicle: --period-ms: Input should be a finite number (got inf)"


def test_vehicle_lat_max_inf_with_frames_is_one_line(no_start):
    args = ["vehicle", "run", "--lat-max-ms", "inf", "--frames", "2"]
    line = one_line(runner.invoke(bevsplit_app, args))
    assert line == "vehicle: --lat-max-ms: Input should be a finite number (got inf)"


def test_vehicle_static_split_999_is_one_line(no_start):
    args = ["vehicle", "run", "--mode", "static", "--split", "999"]
    line = one_line(runner.invoke(bevsplit_app, args))
    assert line == "vehicle: --split 999: the nano model has 16 backbone blocks; a split is 1..16"


def test_the_split_is_checked_against_the_chosen_model(no_start):
    app, seen = recorder(VehicleSettings, "vehicle")
    for model, cfg in CONFIGS.items():
        n = cfg.num_blocks
        ok = runner.invoke(app, ["--mode", "static", "--model", model, "--split", str(n)])
        assert ok.exit_code == 0, ok.output
        assert (seen[-1].model, seen[-1].split) == (model, n)
        line = one_line(
            runner.invoke(app, ["--mode", "static", "--model", model, "--split", str(n + 1)])
        )
        assert line == (
            f"vehicle: --split {n + 1}: the {model} model has {n} backbone blocks; "
            f"a split is 1..{n}"
        )
    assert get_config("base").num_blocks == 33 and get_config("nano").num_blocks == 16


def test_an_unknown_model_is_one_line_naming_the_option(no_start, monkeypatch):
    line = one_line(runner.invoke(bevsplit_app, ["vehicle", "run", "--model", "huge"]))
    assert line.startswith("vehicle: --model: unknown model 'huge'; expected one of test, nano")
    monkeypatch.setenv("BEVSPLIT_VEHICLE_MODEL", "x" * 5000)
    line = one_line(runner.invoke(bevsplit_app, ["vehicle", "run"]))
    assert line.startswith("vehicle: BEVSPLIT_VEHICLE_MODEL: unknown model") and len(line) < 300


# ----------------------------------------------------------------- the split and the profile


def _profile_file(tmp_path: Path, extra_split: int) -> Path:
    data = json.loads(load_profile("nano-cpu").to_json())
    row = json.loads(json.dumps(data["configs"][0]))
    row["split"] = extra_split
    data["configs"].append(row)
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    return path


def test_check_split_names_the_option_and_the_range():
    nano = model_config("nano")
    for split in (1, 16):
        check_split(split, nano)
    for split in (0, 17, 999):
        with pytest.raises(ValueError) as err:
            check_split(split, nano)
        assert str(err.value) == (
            f"--split {split}: the nano model has 16 backbone blocks; a split is 1..16"
        )


def test_a_profile_entry_beyond_the_models_blocks_is_refused(tmp_path):
    path = _profile_file(tmp_path, 999)
    profile = load_profile(path)  # the profile itself knows no model: it loads
    s = VehicleSettings(profile=str(path))
    with pytest.raises(ProfileError) as err:
        check_against_model(s, profile)
    n = len(profile.configs) - 1
    assert str(err.value) == (
        f"--profile '{path}': configs[{n}] (split=999,fp32): the nano model has 16 backbone "
        "blocks (splits 1..16); this profile does not fit --model nano"
    )
    # The same entry fits no model; split 17 fits base but not nano.
    for model in CONFIGS:
        with pytest.raises(ProfileError):
            check_profile(profile, get_config(model))
    p17 = load_profile(_profile_file(tmp_path, 17))
    check_profile(p17, get_config("base"))
    with pytest.raises(ProfileError, match=r"configs\[\d+\] \(split=17,fp32\)"):
        check_profile(p17, get_config("tiny"))


def test_the_shipped_profiles_fit_their_own_models():
    check_profile(load_profile("nano-cpu"), get_config("nano"))
    check_profile(load_profile("paper"), get_config("base"))
    # And the node's default: the settings' model with the profile it resolves.
    s = VehicleSettings()
    check_against_model(s, resolve_profile(s.profile, print))


def test_the_check_takes_the_model_the_node_runs():
    """An injected model (tests, tools) is checked by its own configuration, not the name."""
    s = VehicleSettings(model="base", mode="static", split=20)
    check_against_model(s, load_profile("paper"))
    with pytest.raises(ValueError, match="--split 20: the test model has 16"):
        check_against_model(s, load_profile("paper"), get_config("test"))


def test_the_vehicle_start_up_turns_the_check_into_one_line(tmp_path, monkeypatch):
    """The CLI path of the check: the vehicle's ``run`` builds its node through ``start_node``
    with the errors it turns into one line; the node calls :func:`check_against_model` once it
    has its model and profile (a stand-in node here doing exactly that, so no model is built)."""

    class CheckingNode:
        def __init__(self, settings: VehicleSettings) -> None:
            check_against_model(settings, resolve_profile(settings.profile, print))

    monkeypatch.setattr(vehicle.node, "VehicleNode", CheckingNode)
    monkeypatch.setattr(vehicle.cli, "start_node", _start_then_stop)
    path = _profile_file(tmp_path, 999)
    line = one_line(runner.invoke(bevsplit_app, ["vehicle", "run", "--profile", str(path)]))
    assert line.startswith(f"vehicle: --profile '{path}': configs[")
    assert "(split=999,fp32): the nano model has 16 backbone blocks" in line


def _start_then_stop(node, settings, factory, errors):
    start_node(node, settings, factory, errors)  # exits 2 with one line on the check's error
    raise AssertionError("the check let the node start")


@pytest.mark.skipif(
    "check_against_model" not in inspect.getsource(vehicle.node),
    reason="needs the node's start-up call of vehicle.checks.check_against_model (vehicle/node.py)",
)
def test_the_real_node_refuses_a_profile_beyond_its_model(tmp_path):
    """End to end: the real ``vehicle run`` builds the (small) model, resolves the profile and
    refuses it before opening a socket. Bounded (one frame of 1 ms) should the check be missing."""
    path = _profile_file(tmp_path, 17)
    args = ["vehicle", "run", "--model", "test", "--profile", str(path), "--frames", "1"]
    args += ["--period-ms", "1", "--lat-max-ms", "1", "--out", str(tmp_path / "run")]
    line = one_line(runner.invoke(bevsplit_app, args))
    assert line.startswith(f"vehicle: --profile '{path}': configs[")
    assert "(split=17,fp32): the test model has 16 backbone blocks" in line
    assert not (tmp_path / "run").exists()  # refused before the node made its run folder
