"""What a person sees: ``bevsplit demo`` under a real terminal (tmux at 100 and 140 columns).

The demo runs the emulated engine in the paper's regime for a few seconds inside a detached tmux
session on its own server socket; the screen is captured while it runs (the progress line must
appear before it ends) and at the end (the breakdown tables and the summary must fit the width,
with every digit of report.json's means and no ``…``). The tmux server is always killed. Skips
when tmux is not installed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.reports.breakdown_table import number

pytestmark = [
    pytest.mark.live,
    pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed"),
]

ROOT = Path(__file__).resolve().parents[1]
DONE = "__DEMO_DONE__"
PROGRESS = re.compile(r"\d+ frames? \d+ dlvd \d+ viol \d+ lost \| .* s left")


class Tmux:
    """A tmux server of this test only (``-L``), killed by :meth:`close`."""

    def __init__(self, name: str) -> None:
        self.base = ["tmux", "-L", name]

    def run(self, *args: str) -> str:
        return subprocess.run(
            [*self.base, *args], capture_output=True, text=True, timeout=20, check=True
        ).stdout

    def screen(self) -> str:
        # -J joins lines the terminal wrapped, so a line wider than the pane shows as such.
        return self.run("capture-pane", "-p", "-J", "-S", "-500", "-t", "demo")

    def close(self) -> None:
        subprocess.run([*self.base, "kill-server"], capture_output=True, timeout=20)


def _demo_command(out: Path) -> str:
    args = [
        sys.executable, "-m", "bevsplit.cli", "demo", "--engine", "emulated", "--profile",
        "paper", "--period-ms", "100", "--lat-max-ms", "100", "--duration", "6", "--out",
        str(out),
    ]  # fmt: skip
    # A stale COLUMNS/LINES from the environment would override the terminal's size.
    env = f"env -u CI -u COLUMNS -u LINES PYTHONPATH={ROOT} TERM=xterm-256color"
    return f"cd {ROOT} && {env} {' '.join(args)}; echo {DONE} $?; sleep 120"


@pytest.mark.parametrize("width", [100, 140])
def test_demo_under_tmux_fits_the_terminal(tmp_path, width):
    out = tmp_path / "run"
    tmux = Tmux(f"bevsplit-test-{os.getpid()}-{width}")
    seen_progress, screen = False, ""
    try:
        tmux.run(
            "new-session", "-d", "-s", "demo", "-x", str(width), "-y", "80", _demo_command(out)
        )
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            screen = tmux.screen()
            if DONE in screen:
                break
            seen_progress = seen_progress or bool(PROGRESS.search(screen))
            time.sleep(0.3)
    finally:
        tmux.close()
    (tmp_path / "screen.txt").write_text(screen)  # what a person saw, for a failing run
    assert f"{DONE} 0" in screen, screen
    assert seen_progress, f"no progress line while the demo ran:\n{screen}"
    lines = screen[: screen.index(DONE)].splitlines()
    assert all(len(line) <= width for line in lines), "\n".join(x for x in lines if len(x) > width)
    assert max(len(line) for line in lines) > 90  # the terminal's width was used, not 80
    assert "…" not in screen
    # the breakdown: every configuration's means, whole
    report = json.loads((out / "report.json").read_text())
    text = "\n".join(lines)
    for row in report["breakdown"]:
        for key in ("backbone_ms", "upload_ms", "network_ms", "head_ms", "e2e_ms", "kbytes"):
            assert f" {number(row[key])} " in text, (row["config"], key)
    # the concise summary, and no JSON dump
    summary = json.loads((out / "summary.json").read_text())
    assert re.search(rf"^frames +{summary['frames']}: delivered {summary['delivered']}", text, re.M)
    assert re.search(r"^violations +\d+ \(", text, re.M)
    flat = " ".join(text.split())
    assert re.search(r"accuracy NDS mean [\d.]+ .* in time [\d.]+", flat)
    assert '"settings"' not in text and "{" not in text
    assert len([x for x in lines if x.strip()]) < 60
    for name in ("telemetry.jsonl", "summary.json", "report.json", "timeline.png", "link.json"):
        assert (out / name).is_file(), name
    # the nodes' own foreground lines (not a terminal: plain lines every few seconds)
    assert PROGRESS.search((out / "vehicle.log").read_text())
    assert re.search(r"^cloud: \d+ frames processed", (out / "cloud.log").read_text(), re.M)
