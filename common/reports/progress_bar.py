"""A progress bar for long offline jobs (rendering a world, training): rich on a terminal, a plain
line every few seconds otherwise (or when ``CI`` is set), so logs stay readable."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from common.reports.progress import live_output

PLAIN_EVERY_S = 5.0


@contextmanager
def sample_progress(
    label: str, total: int, unit: str = "samples"
) -> Iterator[Callable[[int, int], None]]:
    """Yields ``advance(done, total)``; shows the count, the rate and the time left."""
    if live_output(sys.stderr):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        with Progress(
            TextColumn(f"{label}"), BarColumn(), MofNCompleteColumn(),
            TextColumn(f"{unit} ·"), TimeElapsedColumn(), TextColumn("· left"), TimeRemainingColumn(),
            transient=True,
        ) as bar:  # fmt: skip
            task = bar.add_task(label, total=total)

            def advance(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            yield advance
        return
    start = time.monotonic()
    last = [start]

    def plain(done: int, total: int) -> None:
        now = time.monotonic()
        if now - last[0] >= PLAIN_EVERY_S or done >= total:
            rate = done / max(now - start, 1e-9)
            left = (total - done) / rate if rate > 0 else float("inf")
            print(
                f"{label}: {done}/{total} {unit}, {rate:.1f}/s, {left:.0f} s left", file=sys.stderr
            )
            last[0] = now

    yield plain
