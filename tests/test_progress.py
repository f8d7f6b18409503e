"""The live status line: a pure renderer, the tracker, the printer's two modes and the tail."""

from __future__ import annotations

import io
import json

import pytest

from common.datasets.metric_names import source_nds
from common.reports.progress import (
    LEGEND,
    ProgressPrinter,
    ProgressSnapshot,
    ProgressTracker,
    TelemetryTail,
    live_output,
    render_status,
)

FULL = ProgressSnapshot(
    frames=80, delivered=79, violations=44, lost=1, config="split=1,fp16",
    bw_estimate_mbps=39.27, bw_true_mbps=18.71, last_e2e_ms=104.6, lat_max_ms=100.0,
    elapsed_s=10.2, duration_s=20.0, note="cloud 79 done, link 800 datagrams",
)  # fmt: skip


def test_render_shows_every_part_when_there_is_room():
    line = render_status(FULL, 140)
    assert line == (
        "80 frames 79 dlvd 44 viol 1 lost | split=1,fp16 | e2e 105/100 ms | "
        "bw 39.3/18.7 Mbit/s | 10 s left | cloud 79 done, link 800 datagrams"
    )


@pytest.mark.parametrize("width", [100, 80, 60, 40])
def test_render_fits_the_width_dropping_the_least_important_first(width):
    line = render_status(FULL, width)
    assert len(line) <= width
    assert line.startswith("80 frames 79 dlvd 44 viol 1 lost")
    kept = line.split(" | ")
    order = ["80 frames", "split=", "e2e", "s left", "bw", "cloud"]  # what is kept longest first
    present = [any(p.startswith(o) or o in p for p in kept) for o in order]
    assert present == sorted(present, reverse=True)  # a part is kept only if the ones before are
    if width == 100:
        assert "bw 39.3/18.7 Mbit/s" in line and "10 s left" in line and "cloud" not in line


def test_render_before_the_first_frame():
    line = render_status(ProgressSnapshot(lat_max_ms=100.0, duration_s=20.0, note="warming up"))
    assert line == "0 frames 0 dlvd 0 viol 0 lost | 20 s left | warming up"
    assert render_status(ProgressSnapshot(frames=1, delivered=1)).startswith("1 frame 1 dlvd")
    assert len(LEGEND) <= 100
    with_nds = render_status(ProgressSnapshot(frames=30, delivered=30, config="split=3,fp16",
                                              nds_window=0.3125, last_e2e_ms=90.0, lat_max_ms=100.0,
                                              nds_label="NDS on the bevsplit world"))  # fmt: skip
    assert "NDS on the bevsplit world 0.31" in with_nds.split(" | ")


def test_the_measured_accuracy_is_named_by_its_frames_and_kept_before_time_left():
    tr = ProgressTracker(lat_max_ms=100.0, duration_s=30.0, nds_label=source_nds("world"))
    tr.add({**_rec(1000.0), "nds_window": 0.3125})
    snap = tr.snapshot(1010.0)
    full = render_status(snap, 200)
    assert "NDS on the bevsplit world 0.31" in full.split(" | ") and "20 s left" in full
    no_bw = " | ".join(p for p in full.split(" | ") if not p.startswith("bw "))
    assert render_status(snap, len(no_bw)) == no_bw  # the bandwidth goes first
    narrow = render_status(snap, len(no_bw) - 1)  # then time left, not the accuracy
    assert "NDS on the bevsplit world 0.31" in narrow.split(" | ") and "s left" not in narrow
    assert source_nds("nuscenes") == "NDS on nuScenes"
    assert ProgressTracker(100.0, 30.0).snapshot(0.0).nds_label == "accuracy"  # never a bare NDS


def _rec(t, config="split=1,fp32", e2e=50.0, lost=False, violation=False):
    return {"capture_time": t, "config": config, "e2e_ms": None if lost else e2e, "lost": lost,
            "violation": violation, "bw_estimate_mbps": 30.0, "bw_true_mbps": 25.0}  # fmt: skip


def test_tracker_counts_and_keeps_the_last_frame():
    tr = ProgressTracker(lat_max_ms=100.0, duration_s=30.0)
    tr.add(_rec(1000.0))
    tr.add(_rec(1000.1, e2e=150.0, violation=True))
    tr.add(_rec(1000.2, config="split=5,fp8", lost=True, violation=True))
    snap = tr.snapshot(1012.0)
    assert (snap.frames, snap.delivered, snap.violations, snap.lost) == (3, 2, 2, 1)
    assert snap.config == "split=5,fp8" and snap.last_e2e_ms is None  # the last one was lost
    assert snap.elapsed_s == pytest.approx(12.0) and snap.time_left_s == pytest.approx(18.0)
    assert snap.bw_estimate_mbps == 30.0 and snap.bw_true_mbps == 25.0


def test_plain_printer_writes_a_line_every_interval():
    out = io.StringIO()
    pr = ProgressPrinter(out, live=False, width=100, plain_interval_s=5.0)
    shown = [pr.show(FULL, t) for t in (0.0, 1.0, 4.9, 5.0, 7.0, 10.1)]
    assert shown == [True, False, False, True, False, True]
    lines = out.getvalue().splitlines()
    assert lines[0] == LEGEND and len(lines) == 4 and "\r" not in out.getvalue()
    assert pr.show(FULL, 10.2, force=True)  # the final line is always shown
    pr.close()
    assert out.getvalue().endswith("\n")


def test_live_printer_rewrites_one_line():
    out = io.StringIO()
    pr = ProgressPrinter(out, live=True, width=100, live_interval_s=0.25)
    pr.show(FULL, 0.0)
    short = ProgressSnapshot(frames=1, delivered=1)
    assert not pr.show(short, 0.1)
    assert pr.show(short, 0.3)
    pr.close()
    text = out.getvalue()
    first, second = text[len(LEGEND) + 1 :].split("\r")[1:]
    assert first == render_status(FULL, 100)
    # the shorter line blanks what is left of the longer one, then the line ends
    assert second == render_status(short, 100).ljust(len(first)) + "\n"


def test_live_only_on_a_terminal_without_ci():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    assert live_output(Tty(), {}) is True
    assert live_output(Tty(), {"CI": "true"}) is False
    assert live_output(io.StringIO(), {}) is False


def test_tail_reads_complete_lines_and_follows_a_rewrite(tmp_path):
    path = tmp_path / "telemetry.jsonl"
    tail = TelemetryTail(path)
    assert tail.read_new() == []  # not there yet
    path.write_text(json.dumps({"seq": 1}) + "\n" + '{"seq": 2')
    assert tail.read_new() == [{"seq": 1}]
    with path.open("a") as f:
        f.write("}\nnot json\n[1]\n\n")
    assert tail.read_new() == [{"seq": 2}]
    assert tail.skipped == 2
    path.write_text(json.dumps({"seq": 9}) + "\n")  # rewritten, shorter: read from the start
    assert tail.read_new() == [{"seq": 9}]


def test_live_printer_does_not_rewrite_an_unchanged_line():
    out = io.StringIO()
    pr = ProgressPrinter(out, live=True, width=100, live_interval_s=0.25, legend=None)
    assert pr.show(FULL, 0.0)
    assert not pr.show(FULL, 1.0)  # the same line: nothing written
    assert out.getvalue().count("\r") == 1
