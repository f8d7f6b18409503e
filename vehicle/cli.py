"""Command-line app of the vehicle node (mounted as ``bevsplit vehicle``)."""

from __future__ import annotations

import typer

app = typer.Typer(name="vehicle", help="The vehicle node.", no_args_is_help=True, add_completion=False)


@app.callback()
def _root() -> None:
    """The vehicle node. Its commands arrive with the live-system issue."""
