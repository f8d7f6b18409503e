"""Common output for benchmarks: a rich table on the terminal and optional JSON."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.table import Table

from bevsplit.console import make_console


class BenchError(Exception):
    """A benchmark was asked for something it cannot do (bad option, unwritable output)."""


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }
    try:
        import torch  # lazy: heavy, and only the model benchmarks need it loaded

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        pass
    return info


def check_json_path(path: Path | None) -> None:
    """Fail before measuring if ``path`` cannot become a JSON file: it is a directory, or a
    regular file stands where one of its folders should be."""
    if path is None:
        return
    if path.is_dir():
        raise BenchError(f"--json {path}: is a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise BenchError(f"--json {path}: {parent} is not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise BenchError(f"--json {path}: {parent} is not writable")
            return


def check_models(models: Sequence[str]) -> None:
    """``--models``: every name a model configuration's."""
    from common.perception.model.configs import MODEL_NAMES

    for m in models:
        if m not in MODEL_NAMES:
            raise BenchError(f"--models: unknown model {m!r}; expected some of {MODEL_NAMES}")


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write a benchmark's results; any failure is a :class:`BenchError` naming the path."""
    check_json_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(payload, indent=2))
    except OSError as exc:
        raise BenchError(f"--json {path}: {exc.strerror or exc}") from None


def emit(
    title: str,
    rows: Sequence[dict[str, Any]],
    json_out: Path | None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Print ``rows`` as a table and, if asked, write them with the machine info as JSON."""
    table = Table(title=title)
    columns: list[str] = []
    for row in rows:
        for key in row:
            if key not in columns:
                columns.append(key)
    for col in columns:
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(*(_fmt(row.get(c)) for c in columns))
    make_console().print(table)
    if json_out is not None:
        payload = {"benchmark": title, "machine": machine(), "rows": list(rows), **(extra or {})}
        write_json(json_out, payload)


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
