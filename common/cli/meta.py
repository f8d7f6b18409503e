"""CLI metadata carried by a settings field (its help panel, extra flag spellings).

Plain data in the field's ``json_schema_extra``, so a settings module states how its fields appear
on the command line without importing typer; :mod:`common.cli.options` reads it.
"""

from __future__ import annotations

from typing import Any

PANEL_KEY = "cli_panel"
ALIASES_KEY = "cli_aliases"


def cli(panel: str | None = None, *aliases: str) -> dict[str, Any]:
    """``json_schema_extra`` for a settings field: the help panel its flag is listed under, and any
    flag spellings accepted besides ``--field-name`` (e.g. ``cli("Run", "--duration")``)."""
    for alias in aliases:
        if not alias.startswith("--") or "/" in alias:
            raise ValueError(f"a flag alias is spelt --name, got {alias!r}")
    extra: dict[str, Any] = {ALIASES_KEY: list(aliases)}
    if panel is not None:
        extra[PANEL_KEY] = panel
    return extra
