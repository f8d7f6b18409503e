"""What a person sees: ``bevsplit demo`` under a real terminal (tmux at 100 and 140 columns, and
a pseudo-terminal of 100 columns, which needs nothing installed).

The demo runs the emulated engine in the paper's regime for a few seconds inside a detached tmux
session on its own server socket; the screen is captured while it runs (the progress line must
appear before it ends) and at the end (the breakdown tables and the summary must fit the width,
with every digit of report.json's means and no ``…``). The tmux server is always killed; the tmux
tests skip when tmux is not installed. The pty test reads the demo's raw output (escape codes
removed, each carriage-return line taken as its last rewrite) and checks the same.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from common.reports.breakdown_table import number

pytestmark = pytest.mark.live
needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")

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


def _demo_args(out: Path) -> list[str]:
    return [
        sys.executable, "-m", "bevsplit.cli", "demo", "--engine", "emulated", "--profile",
        "paper", "--period-ms", "100", "--lat-max-ms", "100", "--duration", "6", "--out",
        str(out),
    ]  # fmt: skip


def _demo_command(out: Path) -> str:
    args = _demo_args(out)
    # A stale COLUMNS/LINES from the environment would override the terminal's size.
    env = f"env -u CI -u COLUMNS -u LINES PYTHONPATH={ROOT} TERM=xterm-256color"
    return f"cd {ROOT} && {env} {' '.join(args)}; echo {DONE} $?; sleep 120"


@needs_tmux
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
    _check_screen(screen[: screen.index(DONE)].splitlines(), width, out)


def _check_screen(lines: list[str], width: int, out: Path) -> None:
    """The tables and the summary fit ``width`` with every digit; the run folder is complete."""
    assert all(len(line) <= width for line in lines), "\n".join(x for x in lines if len(x) > width)
    assert max(len(line) for line in lines) > 90  # the terminal's width was used, not 80
    assert not any("…" in line for line in lines)
    # the breakdown: every configuration's means, whole
    report = json.loads((out / "report.json").read_text())
    text = "\n".join(lines)
    for row in report["breakdown"]:
        for key in ("backbone_ms", "upload_ms", "network_ms", "head_ms", "e2e_ms", "kbytes"):
            cell = rf" {re.escape(number(row[key]))}( |$)"  # whole, never cut
            assert re.search(cell, text, re.M), (row["config"], key)
    # the concise summary, and no JSON dump
    summary = json.loads((out / "summary.json").read_text())
    assert re.search(rf"^frames +{summary['frames']}: delivered {summary['delivered']}", text, re.M)
    assert re.search(r"^violations +\d+ \(", text, re.M)
    flat = " ".join(text.split())
    assert re.search(r"accuracy profile's NDS: mean [\d.]+ .* in time [\d.]+", flat)
    assert '"settings"' not in text and "{" not in text
    assert len([x for x in lines if x.strip()]) < 60
    for name in ("telemetry.jsonl", "summary.json", "report.json", "timeline.png", "link.json"):
        assert (out / name).is_file(), name
    # the nodes' own foreground lines (not a terminal: plain lines every few seconds)
    assert PROGRESS.search((out / "vehicle.log").read_text())
    assert re.search(r"^cloud: \d+ frames processed", (out / "cloud.log").read_text(), re.M)


ESCAPE = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")


def test_demo_under_a_pty_fits_100_columns(tmp_path):
    out = tmp_path / "run"
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 60, 100, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "COLUMNS", "LINES")}
    env.update(PYTHONPATH=str(ROOT), TERM="xterm-256color")
    proc = subprocess.Popen(
        _demo_args(out), cwd=ROOT, env=env, stdin=slave, stdout=slave, stderr=slave,
        start_new_session=True,
    )  # fmt: skip
    os.close(slave)
    raw = b""
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                raw += chunk
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        os.close(master)
    text = ESCAPE.sub("", raw.decode("utf-8", "replace")).replace("\r\n", "\n")
    (tmp_path / "output.txt").write_text(text)
    assert rc == 0, text[-3000:]
    # the progress line was rewritten in place (carriage returns) while the demo ran
    rewrites = [seg for line in text.split("\n") for seg in line.split("\r")[1:]]
    assert len([x for x in rewrites if PROGRESS.search(x)]) >= 2, text[:3000]
    screen = [line.split("\r")[-1].rstrip() for line in text.split("\n")]
    _check_screen(screen, 100, out)
