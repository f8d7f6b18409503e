"""Command-line app of the link node (mounted as ``bevsplit link``)."""

from __future__ import annotations

import typer

app = typer.Typer(name="link", help="The link node.", no_args_is_help=True, add_completion=False)


@app.callback()
def _root() -> None:
    """The link node. Its commands arrive with the live-system issue."""
