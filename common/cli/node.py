"""What the three node CLIs (cloud, link, vehicle) share besides their generated options (see
:mod:`common.cli.options`): building the node with one-line start-up errors, the exit summary, and
the ``status`` command."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import typer
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.errors import fail
from common.cli.files import write_output
from common.cli.meta import cli
from common.cli.options import node_command
from common.net.status import request_status
from common.net.transport import TransportError

S = TypeVar("S")
N = TypeVar("N")


def start_node(
    node: str,
    settings: S,
    factory: Callable[[S], N],
    errors: tuple[type[BaseException], ...] = (ValueError, OSError),
) -> N:
    """``factory(settings)``; any of ``errors`` is one line naming the problem and exit code 2."""
    try:
        return factory(settings)
    except errors as exc:
        fail(str(exc), node)


def write_summary(text: str, path: Path | None) -> None:
    """The exit summary on stdout and, when asked, in a file (``--summary``)."""
    if path is not None:
        write_output(path, text + "\n", "--summary")
    typer.echo(text)


class StatusSettings(BaseSettings):
    """``bevsplit NODE status URL``: the options besides the URL."""

    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_STATUS_", extra="forbid", allow_inf_nan=False, frozen=True
    )

    timeout_s: float = Field(
        1.0,
        ge=0.001,
        description="Seconds to wait for the reply.",
        json_schema_extra=cli(flag="--timeout"),
    )


def add_status_command(app: typer.Typer, node: str, example_url: str) -> None:
    """``bevsplit NODE status URL``: a running node's counters as JSON."""

    @app.command("status")
    @node_command(StatusSettings, f"{node} status")
    def status_cmd(
        settings: StatusSettings,
        url: str = typer.Argument(..., help=f"The {node}'s status endpoint, e.g. {example_url}."),
    ) -> None:
        """Ask a running node for its counters and print them as JSON."""
        try:
            reply = request_status(url, timeout_s=settings.timeout_s)
        except (TimeoutError, TransportError) as exc:
            fail(str(exc), f"{node} status", code=1)
        typer.echo(json.dumps(reply, indent=2))
