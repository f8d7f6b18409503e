"""Figures fit their titles: the timeline's title (the run's accuracy line, about 200 characters)
lies inside the figure and above its panels, however long it is."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest

from common.reports.run_report import accuracy_text
from common.reports.run_timeline import timeline_figure
from common.reports.titles import fit_suptitle

SUMMARY = {
    "accuracy": {
        "metric": "proxy:box-agreement",
        "mean": 0.946,
        "in_time": 0.812,
        "in_time_rule": {
            "description": "late or lost frames score 0: the vehicle keeps no onboard result for "
            "a frame it sent to the cloud"
        },
    }
}


def records(n: int = 30) -> list[dict]:
    return [
        {
            "capture_time": 1.7e9 + 0.1 * i, "config": "split=5,fp8" if i % 3 else "split=3,fp16",
            "bw_true_mbps": 20.0, "bw_estimate_mbps": 18.0 + i % 4, "bw_sample_mbps": 19.0,
            "e2e_ms": 80.0 + i, "violation": i % 7 == 0, "lost": i % 11 == 0,
        }
        for i in range(n)
    ]  # fmt: skip


def _inside(fig, text) -> tuple[object, object]:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    return text.get_window_extent(renderer), fig.bbox


@pytest.mark.parametrize("repeat", [1, 3])
def test_the_timelines_title_lies_inside_the_figure_and_above_its_panels(repeat):
    title = " ".join([accuracy_text(SUMMARY)] * repeat)
    assert len(title) > 170
    fig = timeline_figure(records(), 300.0, title)
    try:
        box, page = _inside(fig, fig._suptitle)
        assert page.x0 <= box.x0 and box.x1 <= page.x1, (box, page)
        assert page.y0 <= box.y0 and box.y1 <= page.y1, (box, page)
        top = max(ax.get_tightbbox(fig.canvas.get_renderer()).y1 for ax in fig.axes)
        assert top <= box.y0 + 1, "the title overlaps the top panel"
        assert fig._suptitle.get_text().replace("\n", " ") == title  # nothing dropped
    finally:
        plt.close(fig)


def test_a_short_title_stays_on_one_line_and_a_long_one_is_wrapped():
    fig = plt.figure(figsize=(6, 4))
    try:
        assert "\n" not in fit_suptitle(fig, "a short title", fontsize=8).get_text()
        long = fit_suptitle(fig, "word " * 80, fontsize=8)
        box, page = _inside(fig, long)
        assert long.get_text().count("\n") >= 2 and box.width <= page.width
    finally:
        plt.close(fig)


def test_the_timeline_names_the_world_its_accuracies_were_measured_on():
    summary = {
        "accuracy": {**SUMMARY["accuracy"], "metric": "NDS",
                     "label": "NDS on the bevsplit world (seed 5000)"},
        "accuracy_vs_ground_truth": {
            "metric": "NDS on the bevsplit world (seed 5000)", "frames": 30,
            "delivered": {"nds": 0.301}, "in_time": {"nds": 0.257},
        },
    }  # fmt: skip
    title = accuracy_text(summary)
    assert title.startswith("profile accuracy (NDS on the bevsplit world (seed 5000)): mean 0.946")
    assert "measured: NDS on the bevsplit world (seed 5000) 0.301" in title
    assert "in time 0.257" in title
    assert "(NDS)" not in title and "NDS:" not in title  # never a bare NDS for the world
    fig = timeline_figure(records(), 300.0, title)
    try:
        assert fig._suptitle.get_text().replace("\n", " ") == title
    finally:
        plt.close(fig)
