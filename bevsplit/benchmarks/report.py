"""Common output for benchmarks: a rich table on the terminal and optional JSON."""

from __future__ import annotations

import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.table import Table


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    import os

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        pass
    return info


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
    from bevsplit.console import make_console

    make_console().print(table)
    if json_out is not None:
        payload = {"benchmark": title, "machine": machine(), "rows": list(rows), **(extra or {})}
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(payload, indent=2))


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
