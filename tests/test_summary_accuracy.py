"""Accuracy within the deadline beside the paper's mean accuracy, on hand-computed small cases."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.adaptation.evaluation import DYNAMIC, evaluate, static_name
from common.adaptation.in_time import ZERO_RULE, InTimeRule, in_time_scores, mean_in_time
from common.adaptation.profile import load_profile, parse_profile
from common.adaptation.traces import parse_trace
from common.reports.profile_report import table_rows
from vehicle.summary import config_accuracies, merge_accuracy, summarize


def _config(mode, split, precision, accuracy, local_ms, payload_bits, enabled=True):
    return {
        "mode": mode, "split": split, "precision": precision, "accuracy": accuracy,
        "payload_bits": payload_bits, "enabled": enabled,
        "components": [{"name": "backbone", "stage": "local", "mean_ms": local_ms}],
    }  # fmt: skip


@pytest.fixture(scope="module")
def tiny():
    """A (0.8, 10 ms + 1 Mbit) and B (0.5, 10 ms + 0.1 Mbit), an onboard row (0.6, 100 ms) off.

    At 10 Mbit/s A takes 110 ms, B 20 ms; at 2 Mbit/s A 510 ms, B 60 ms."""
    data = {
        "format": "bevsplit-profile", "version": 1, "name": "tiny",
        "source": {"kind": "paper", "description": "hand-made"},
        "accuracy_metric": {"name": "NDS"},
        "configs": [
            _config("hybrid", 1, "fp32", 0.8, 10.0, 1_000_000),
            _config("hybrid", 5, "fp8", 0.5, 10.0, 100_000),
            _config("onboard", None, "fp16", 0.6, 100.0, 0, enabled=False),
        ],
    }  # fmt: skip
    return parse_profile(json.dumps(data))


TRACE = "0,10\n1,2\n2,10\n3,2\n"  # Mbit/s, one decision per sample
A, B = static_name("split=1,fp32"), static_name("split=5,fp8")


def test_in_time_scores_zero_and_fallback():
    acc, ok = [0.8, 0.8, 0.5], [True, False, False]
    assert in_time_scores(acc, ok).tolist() == [0.8, 0.0, 0.0]
    rule = InTimeRule("onboard,fp16", 0.6)
    assert in_time_scores(acc, ok, rule).tolist() == [0.8, 0.6, 0.6]
    # the fallback counts only where it was itself in time
    assert in_time_scores(acc, ok, rule, [True, True, False]).tolist() == [0.8, 0.6, 0.0]
    assert mean_in_time([], []) is None
    with pytest.raises(ValueError, match="shape"):
        in_time_scores([0.8], [True, False])


def test_rules_say_what_they_score():
    assert ZERO_RULE.name == "zero" and "score 0" in ZERO_RULE.describe()
    rule = InTimeRule("onboard,fp16", 0.6)
    assert rule.name == "fallback:onboard,fp16"
    assert rule.as_dict()["fallback_accuracy"] == 0.6 and "onboard,fp16" in rule.describe()


def test_evaluation_scores_late_steps_zero_by_default(tiny):
    res = evaluate(parse_trace(TRACE), tiny, [120], [1.0])
    a, b, dyn = (res.row(120, 1.0, p) for p in (A, B, DYNAMIC))
    # A: on time at 10 Mbit/s (110 ms), late at 2 (510 ms): the paper's mean keeps 0.8
    assert a.mean_accuracy == pytest.approx(0.8) and a.violations == 2
    assert a.accuracy_in_time == pytest.approx((0.8 + 0 + 0.8 + 0) / 4)
    assert b.mean_accuracy == b.accuracy_in_time == pytest.approx(0.5)
    # oracle: A at 10, B at 2, never late
    assert dyn.mean_accuracy == dyn.accuracy_in_time == pytest.approx((0.8 + 0.5) / 2)
    summary = res.summary()
    assert summary["accuracy_in_time_rule"]["rule"] == "zero"
    row = next(r for r in summary["rows"] if r["policy"] == A)
    assert row["accuracy_in_time"] == pytest.approx(0.4) and row["mean_accuracy"] == 0.8


def test_evaluation_late_fallback_counts_only_when_the_fallback_is_in_time(tiny):
    trace = parse_trace(TRACE)
    res = evaluate(trace, tiny, [120, 90], [1.0], late_fallback="onboard,fp16")
    assert res.in_time_rule == InTimeRule("onboard,fp16", 0.6)
    # lat_max 120: the onboard result (100 ms) is in time for A's late steps
    assert res.row(120, 1.0, A).accuracy_in_time == pytest.approx((0.8 + 0.6 + 0.8 + 0.6) / 4)
    # lat_max 90: A is late everywhere (110 and 510 ms) and the onboard result too (100 ms)
    assert res.row(90, 1.0, A).accuracy_in_time == 0.0
    assert res.row(90, 1.0, A).mean_accuracy == pytest.approx(0.8)
    with pytest.raises(ValueError, match="not in profile"):
        evaluate(trace, tiny, [120], [1.0], late_fallback="onboard,fp8")


def _line(config, *, lost=False, violation=False, e2e=50.0, precision=None):
    return {
        "config": config, "precision": precision, "lost": lost, "violation": violation,
        "e2e_ms": None if lost else e2e, "bw_estimate_mbps": None, "bw_true_mbps": None,
    }  # fmt: skip


def test_run_summary_has_both_measures(tiny):
    rows = [
        _line("split=1,fp32"),
        _line("split=1,fp32", violation=True, e2e=300.0),  # late: scores 0 in time
        _line("split=5,fp8", lost=True, violation=True),  # lost: scores 0 in time
        _line("split=5,fp8"),
        _line("onboard"),  # a fallback frame: the profile's onboard row (0.6), on time
        _line("split=9,fp16"),  # not in the profile: left out of both, counted
    ]
    acc = summarize(rows, 120.0, config_accuracies(tiny), "NDS")["accuracy"]
    assert acc["metric"] == "NDS"
    assert acc["mean"] == pytest.approx((0.8 + 0.8 + 0.5 + 0.5 + 0.6) / 5)
    assert acc["in_time"] == pytest.approx((0.8 + 0 + 0 + 0.5 + 0.6) / 5)
    assert acc["in_time_rule"]["rule"] == "zero"
    assert (acc["scored_frames"], acc["unscored_frames"]) == (5, 1)


def test_run_summary_without_a_profile_says_none():
    acc = summarize([_line("split=1,fp32")], 100.0)["accuracy"]
    assert acc["mean"] is None and acc["in_time"] is None and acc["unscored_frames"] == 1


def test_fleet_accuracy_weights_vehicles_by_frames(tiny):
    table = config_accuracies(tiny)
    v1 = summarize([_line("split=1,fp32")] * 3, 120.0, table, "NDS")["accuracy"]
    v2 = summarize([_line("split=5,fp8", violation=True)], 120.0, table, "NDS")["accuracy"]
    fleet = merge_accuracy([v1, v2])
    assert fleet["mean"] == pytest.approx((3 * 0.8 + 0.5) / 4)
    assert fleet["in_time"] == pytest.approx((3 * 0.8 + 0) / 4)
    assert fleet["scored_frames"] == 4
    assert np.isclose(merge_accuracy([])["scored_frames"], 0)


def test_evaluate_cli_writes_and_prints_both_measures(tmp_path):
    import csv

    from typer.testing import CliRunner

    from bevsplit.cli import app

    out = tmp_path / "ev"
    args = ["evaluate", "--lat-max", "100", "--budget", "1.0", "--out", str(out), "--no-plots"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["accuracy_in_time_rule"]["rule"] == "zero"
    hi = next(x for x in summary["rows"] if x["policy"] == A)
    # the paper's (split=1, fp32): 0.52 on every step; in time only on the steps it meets 100 ms
    assert hi["mean_accuracy"] == pytest.approx(0.52)
    assert hi["accuracy_in_time"] == pytest.approx(0.52 * (1 - hi["violation_rate"]))
    with (out / "summary.csv").open() as f:
        first = next(csv.DictReader(f))
    assert "accuracy_in_time" in first
    text = " ".join(r.output.split())  # titles wrap over the table's width
    assert "mean accuracy (the paper's measure)" in text and "accuracy in time" in text
    assert f"{hi['accuracy_in_time']:.3f}" in r.output
    tables = [line for line in r.output.splitlines() if not line.startswith("wrote ")]
    assert max(len(line) for line in tables) <= 100


@pytest.mark.parametrize(
    ("name", "label"),
    [
        ("micro-world-cpu-onnx", "NDS on the bevsplit world (seed 5000)"),  # measured on the world
        ("paper", "NDS"),  # the devkit's score on nuScenes, as published
        ("nano-cpu", "proxy:box-agreement"),
    ],
)
def test_a_profiles_accuracy_is_labelled_by_the_frames_it_was_measured_on(name, label):
    metric = load_profile(name).accuracy_metric
    assert metric.label == label
    acc = summarize([_line("split=1,fp32")], 120.0, {"split=1,fp32": 0.3}, metric.name,
                    metric.label)["accuracy"]  # fmt: skip
    assert (acc["metric"], acc["label"]) == (metric.name, label)
    assert merge_accuracy([acc, acc])["label"] == label
    assert table_rows(load_profile(name))[0][-1] == label  # the profile table's column
