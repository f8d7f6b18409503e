"""What the three node CLIs (cloud, link, vehicle) share: settings from flags and environment,
start-up errors, the exit summary, and the ``status`` command."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import typer

S = TypeVar("S")
N = TypeVar("N")


def start_node(
    node: str,
    settings_cls: type[S],
    flags: Mapping[str, Any],
    factory: Callable[[S], N],
    errors: tuple[type[BaseException], ...] = (ValueError, OSError),
) -> tuple[S, N]:
    """Settings from the flags given (the rest from ``BEVSPLIT_<NODE>_*`` variables and defaults),
    then ``factory(settings)``; any failure is one line naming the problem and exit code 2."""
    from pydantic import ValidationError

    fields = settings_cls.model_fields  # type: ignore[attr-defined]
    given = {k: v for k, v in flags.items() if k in fields and v is not None}
    try:
        settings = settings_cls(**given)
        return settings, factory(settings)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
        typer.echo(f"{node}: bad configuration: {problems}", err=True)
        raise typer.Exit(2) from None
    except errors as exc:
        typer.echo(f"{node}: {exc}", err=True)
        raise typer.Exit(2) from None


def write_summary(text: str, path: Path | None) -> None:
    """The exit summary on stdout and, when asked, in a file."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    typer.echo(text)


def add_status_command(app: typer.Typer, node: str, example_url: str) -> None:
    """``bevsplit NODE status URL``: a running node's counters as JSON."""

    @app.command("status")
    def status_cmd(
        url: str = typer.Argument(..., help=f"The {node}'s status endpoint, e.g. {example_url}."),
        timeout_s: float = typer.Option(1.0, "--timeout", help="Seconds to wait for the reply."),
    ) -> None:
        """Ask a running node for its counters and print them as JSON."""
        from common.net.status import request_status
        from common.net.transport import TransportError

        try:
            reply = request_status(url, timeout_s=timeout_s)
        except (TimeoutError, TransportError) as exc:
            typer.echo(f"{node} status: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(json.dumps(reply, indent=2))
