"""Command-line app of the cloud node (mounted as ``bevsplit cloud``)."""

from __future__ import annotations

import typer

app = typer.Typer(name="cloud", help="The cloud node.", no_args_is_help=True, add_completion=False)


@app.callback()
def _root() -> None:
    """The cloud node. Its commands arrive with the live-system issue."""
