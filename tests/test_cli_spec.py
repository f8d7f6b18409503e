"""The commands whose options moved from hand-written ``typer.Option`` calls to settings models
(``@node_command``) keep every flag, default and flag-ness they had: their options as written
down before the change (``tests/data/cli_options_2026-12-24.json``, made by ``tests/cli_spec.py``)
against the options now. A boolean may gain its ``--no-`` spelling.

And every command's options come from a settings model, except the commands listed in
:data:`NOT_YET` (hand-written still; the list may only shrink)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import typer

from bevsplit.cli import app
from tests.cli_spec import spec

BEFORE = json.loads((Path(__file__).parent / "data" / "cli_options_2026-12-24.json").read_text())
NOW = spec(app)
#: Commands whose options are still written by hand (with their reason: another branch owns them,
#: or they are not converted yet). None now.
NOT_YET: set[str] = set()
#: Defaults changed on purpose since the options were written down: (command, flag) -> (was, is).
CHANGED_DEFAULTS = {
    # the demo runs the trained micro model (issue 24), with its shipped checkpoint
    ("bevsplit demo", "--model"): ("nano", "micro"),
}


@pytest.mark.parametrize("command", sorted(BEFORE))
def test_a_converted_command_keeps_its_flags_and_defaults(command):
    before, now = BEFORE[command], NOW[command]
    assert set(now) >= set(before), f"{command} lost {sorted(set(before) - set(now))}"
    for flag, old in before.items():
        new = now[flag]
        if flag.startswith("<"):  # an argument
            assert new == old, (command, flag)
            continue
        if (command, flag) in CHANGED_DEFAULTS:
            assert (old["default"], new["default"]) == CHANGED_DEFAULTS[command, flag]
            old = {**old, "default": new["default"]}
        for key in ("opts", "default", "is_flag", "multiple"):
            assert new[key] == old[key], (command, flag, key, old[key], new[key])
        assert set(new["secondary"]) >= set(old["secondary"]), (command, flag)
        assert set(new["secondary"]) <= set(old["secondary"]) | {f"--no-{flag[2:]}"}


def _callbacks(app_: typer.Typer, path: str = "bevsplit"):
    """(command path, its callback) for every command and group callback with options."""
    for info in app_.registered_commands:
        name = info.name or info.callback.__name__.replace("_", "-")
        yield f"{path} {name}", info.callback
    for group in app_.registered_groups:
        sub = group.typer_instance
        name = group.name or sub.info.name
        if sub.registered_callback is not None and sub.registered_callback.callback is not None:
            yield f"{path} {name}", sub.registered_callback.callback
        yield from _callbacks(sub, f"{path} {name}")


def test_every_command_takes_its_options_from_a_settings_model():
    hand = set()
    for path, callback in _callbacks(app):
        options = NOW.get(path, {})
        if any(not o.startswith("<") for o in options) and not hasattr(
            callback, "__node_settings__"
        ):
            hand.add(path)
    assert hand <= NOT_YET, f"options written by hand: {sorted(hand - NOT_YET)}"
    assert set(NOW) >= NOT_YET, sorted(NOT_YET - set(NOW))  # no stale names
    converted = set(BEFORE) - NOT_YET  # written down before they were converted
    assert converted & hand == set()
    assert len(converted) == 32
