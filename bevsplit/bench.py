"""``bevsplit bench ...``: benchmarks that print a table and can write JSON.

Each command is a thin wrapper; the measuring code lives in ``bevsplit/benchmarks/``.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(name="bench", help="Benchmarks (tables on the terminal, --json FILE).", no_args_is_help=True)

JsonOption = typer.Option(None, "--json", help="Also write the results as JSON to this file.")


@app.command("core")
def bench_core(
    json_out: Path | None = JsonOption,
    repeats: int = typer.Option(5, help="Repetitions of the whole-grid evaluation."),
) -> None:
    """optPar call time and the whole default evaluation grid over a 654-sample trace."""
    from bevsplit.benchmarks import core

    core.run(json_out=json_out, repeats=repeats)
