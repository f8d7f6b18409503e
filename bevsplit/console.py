"""The terminal console of the CLI: full width on a terminal, 140 columns when piped or captured."""

from __future__ import annotations

from rich.console import Console


def make_console() -> Console:
    console = Console()
    if not console.is_terminal:  # piped or captured: don't squeeze tables to 80 columns
        console = Console(width=140)
    return console
