"""The fleet study's coordination figure (common/reports/fleet_plots.py): no text overlaps another,
the worker labels lie inside the axes (above the x tick labels, however many points sit at 0),
the legend beside the axes; and the label spreading it rests on."""

from __future__ import annotations

import itertools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.reports.fleet_plots import coordination_axes, spread_labels, study_title

VEHICLES = (1, 2, 5, 10, 25)


def rows(capacities=(12.9, 25.8, 51.6, 103.2)) -> list[dict]:
    """The packet-level study's shape: four capacities, two adaptations, the accuracy falling to
    0 at 10 and 25 vehicles on the small cells (many points on the x axis, as measured)."""
    out = []
    for b, cap in enumerate(capacities):
        for a in ("independent", "coordinated"):
            for v in VEHICLES:
                acc = max(0.0, 0.52 - (0.6 if a == "independent" else 0.3) * v / cap * 4)
                out.append({
                    "adaptation": a, "budget": 2.0 ** (b - 1), "capacity_mbps": cap,
                    "vehicles": v, "accuracy_within_deadline": acc,
                    "workers_needed": 1 if v == 1 or acc == 0 else 16 if v >= 5 else 4,
                })  # fmt: skip
    return out


def _texts(fig) -> list:
    fig.canvas.draw()
    return [
        t
        for t in fig.findobj(matplotlib.text.Text)
        if t.get_visible() and t.get_text().strip() and t.figure is fig
    ]


@pytest.mark.parametrize("capacities", [(12.9, 25.8, 51.6, 103.2), (13.3,), (0.5, 0.6)])
def test_no_text_of_the_coordination_figure_overlaps_another(capacities):
    fig = coordination_axes(rows(capacities), "paper profile, shared cell (packet level)")
    try:
        texts = _texts(fig)
        renderer = fig.canvas.get_renderer()
        # The text's own box (an annotation's would include its leader line).
        boxes = [(t.get_text(), matplotlib.text.Text.get_window_extent(t, renderer)) for t in texts]
        labels = [b for b in boxes if b[0].startswith("w") and b[0][1:].isdigit()]
        assert len(labels) == len(rows(capacities))  # one label per point, none dropped
        assert any(t == "25" for t, _ in boxes)  # the x tick labels are among the texts checked
        for (ta, a), (tb, b) in itertools.combinations(boxes, 2):
            assert not a.overlaps(b), f"{ta!r} {a} overlaps {tb!r} {b}"
        axes = fig.axes[0].get_window_extent(renderer)
        for text, box in labels:
            assert axes.x0 <= box.x0 and box.x1 <= axes.x1, (text, box, axes)
            assert axes.y0 <= box.y0 and box.y1 <= axes.y1, (text, box, axes)
        legend = fig.axes[0].get_legend().get_window_extent(renderer)
        assert not legend.overlaps(axes) and legend.x1 <= fig.bbox.x1
    finally:
        plt.close(fig)


def test_the_title_is_drawn_from_the_saved_study():
    doc = {"profile": "paper", "cell": "shared", "cell_model": "flow", "period_ms": 100.0,
           "lat_max_ms": 100.0, "estimator": "last", "duration_s": 60.0}  # fmt: skip
    assert study_title(doc) == (
        "paper profile, shared cell (flow level), 10 Hz, lat_max 100 ms, last, 60 s simulated"
    )
    older = {k: v for k, v in doc.items() if k != "cell_model"}  # before the flow level existed
    assert "(packet level)" in study_title(older)


def test_labels_already_apart_stay_where_they_are():
    assert spread_labels([30.0, 10.0, 50.0], 8.0, 0.0, 100.0) == [30.0, 10.0, 50.0]


def test_labels_on_one_point_are_centred_on_it_and_pushed_off_the_bottom():
    assert spread_labels([50.0, 50.0, 50.0], 8.0, 0.0, 100.0) == [42.0, 50.0, 58.0]
    assert spread_labels([0.0, 0.0], 8.0, 5.0, 100.0) == [5.0, 13.0]
    assert spread_labels([100.0, 99.0], 8.0, 0.0, 100.0) == [100.0, 92.0]


@given(
    st.lists(st.floats(0, 200, allow_nan=False), min_size=1, max_size=12),
    st.floats(1, 10),
)
def test_spread_labels_are_a_gap_apart_in_bounds_and_keep_their_order(wanted, gap):
    low, high = 0.0, 200.0
    placed = spread_labels(wanted, gap, low, high)
    assert len(placed) == len(wanted)
    order = sorted(range(len(wanted)), key=lambda i: wanted[i])
    ys = [placed[i] for i in order]
    assert all(b - a >= gap - 1e-9 for a, b in itertools.pairwise(ys))
    if (len(wanted) - 1) * gap <= high - low:  # they fit: all inside
        assert all(low - 1e-9 <= y <= high + 1e-9 for y in placed)
