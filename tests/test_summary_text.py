"""The concise summary and the breakdown tables fit 100 columns with every digit."""

from __future__ import annotations

import io
import json
import re

import pytest
from rich.console import Console

from common.reports.breakdown_table import LEGEND, number, print_breakdown
from common.reports.summary_text import selection_text, summary_lines
from vehicle.summary import summarize

SUMMARY = {
    "frames": 200, "delivered": 190, "lost": 10, "violations": 37, "fallback_frames": 4,
    "lat_max_ms": 2000.0,
    "latency_ms": {"p50": 1019.37, "p95": 7572.44, "max": 12345.6, "mean": 1500.0},
    "selection": {"split=1,fp32": 0.5, "split=12,fp16": 0.25, "split=3,fp8": 0.1,
                  "split=4,fp8": 0.05, "split=5,fp8": 0.05, "split=6,fp8": 0.03,
                  "onboard": 0.02},
    "estimator_error": {"samples": 180, "mean_abs_mbps": 4.404, "mean_rel": 0.1451,
                        "rmse_mbps": 6.3217},
    "accuracy": {"metric": "proxy:box-agreement", "mean": 0.9581, "in_time": 0.7812,
                 "in_time_rule": {"rule": "zero", "description": "late or lost frames score 0"},
                 "scored_frames": 196, "unscored_frames": 4},
    "settings": {"estimator": "ewma"}, "engine": "torch", "profile": "nano-cpu",
}  # fmt: skip


@pytest.mark.parametrize("width", [100, 80])
def test_summary_lines_fit_and_carry_the_figures(width):
    lines = summary_lines(SUMMARY, "runs/demo", width=width)
    assert all(len(x) <= width for x in lines)
    assert len(lines) <= 16
    text = " ".join(" ".join(lines).split())
    for want in ("200: delivered 190, lost 10, fallback 4", "37 (18.5 %) missed lat_max 2000 ms",
                 "p50 1019.4 ms, p95 7572.4 ms, max 12345.6 ms", "split=1,fp32 50 %",
                 "2 others 5 %", "ewma: mean |error| 4.40 Mbit/s (14.5 %), RMSE 6.32 Mbit/s",
                 "profile's proxy:box-agreement: mean 0.958", "in time 0.781", "late or lost frames score 0",
                 "4 frames not in the profile left out", "runs/demo/: summary.json"):  # fmt: skip
        assert want in text, want


def test_selection_text_orders_and_sums_the_tail():
    assert selection_text({"a": 0.2, "b": 0.7, "c": 0.1}, top=2) == "b 70 %, a 20 %, 1 others 10 %"
    assert selection_text({}) == "-"


def test_summary_of_real_records_reads_back():
    rows = [{"config": "split=1,fp32", "lost": False, "violation": False, "e2e_ms": 80.0}] * 3
    s = summarize(rows, 100.0, {"split=1,fp32": 0.5}, "NDS")
    lines = summary_lines(s)
    assert lines[0].split() == ["frames", "3:", "delivered", "3,", "lost", "0"]
    text = " ".join(" ".join(lines).split())
    assert "profile's NDS: mean 0.500" in text and "in time 0.500" in text


def test_a_profile_measured_on_the_world_and_the_measured_accuracy_name_the_world():
    rows = [{"config": "split=1,fp32", "lost": False, "violation": False, "e2e_ms": 80.0}] * 3
    s = summarize(
        rows, 100.0, {"split=1,fp32": 0.3}, "NDS", "NDS on the bevsplit world (seed 5000)"
    )
    s["accuracy_vs_ground_truth"] = {
        "metric": "NDS on the bevsplit world (seed 7)", "frames": 3, "delivered_frames": 3,
        "delivered": {"nds": 0.25}, "in_time": {"nds": 0.2},
    }  # fmt: skip
    text = " ".join(" ".join(summary_lines(s)).split())
    assert "profile's NDS on the bevsplit world (seed 5000): mean 0.300" in text
    assert "NDS on the bevsplit world (seed 7): 0.250 over the 3 delivered frames" in text
    assert " NDS mean" not in text and "NDS:" not in text  # no world figure is called plain NDS


def _row(config, big):
    stages = ("backbone", "compress", "inference", "upload", "network", "decompress", "head", "cpm")
    row = {"config": config, "frames": 12345, "delivered": 12000, "lost": 345, "violations": 999}
    for i, s in enumerate(stages):
        row[f"{s}_ms"] = big + i + 0.04
        row[f"{s}_std_ms"] = 1.0
    row.update(
        e2e_ms=big * 1.5,
        e2e_std_ms=big / 3,
        predicted_ms=big * 1.4,
        mean_abs_prediction_error_ms=big / 7,
        mean_prediction_error_ms=0.0,
        kbytes=big * 2,
    )
    return row  # fmt: skip


@pytest.mark.parametrize("big", [1019.37, 7572.44, 99_999.0])
def test_breakdown_fits_100_columns_with_every_digit(big):
    rows = [_row("split=12,fp16", big), _row("onboard", big)]
    buf = io.StringIO()
    console = Console(file=buf, width=100, color_system=None, legacy_windows=False)
    print_breakdown(rows, "run runs/demo: 24690 frames, lat_max 2000.0 ms", console)
    text = buf.getvalue()
    assert "…" not in text
    assert all(len(line) <= 100 for line in text.splitlines())
    for r in rows:
        for key in ("backbone_ms", "inference_ms", "cpm_ms", "e2e_ms", "predicted_ms", "kbytes"):
            assert f" {number(r[key])} " in text, key  # whole, never cut
    assert "12345" in text and "split=12,fp16" in text
    assert " ".join(LEGEND.split()) in " ".join(text.split())


def test_numbers_keep_their_digits():
    assert number(1019.37) == "1019.4" and number(7572.44) == "7572.4"
    assert number(12345.6) == "12346" and number(None) == "-"


def test_a_share_or_a_unit_never_wraps_away_from_its_number():
    lines = summary_lines(SUMMARY, width=60)
    assert all(len(x) <= 60 for x in lines)
    for line in lines:
        assert not re.match(r"^ +(%|ms|Mbit/s)\b", line), line
        assert not re.search(r"split=\S+$", line), line  # a configuration keeps its share


def _fake_run(out):
    """A run folder as the demo leaves it, and run_demo's return value."""
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        {"config": "split=1,fp32", "capture_time": 100.0 + i, "e2e_ms": 1019.37 + i,
         "backbone_ms": 347.1, "lost": False, "violation": False, "bytes": 984_900,
         "predicted_ms": 1000.0}
        for i in range(3)
    ]  # fmt: skip
    (out / "telemetry.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    summary = summarize(lines, 2000.0, {"split=1,fp32": 0.962}, "proxy:box-agreement")
    summary["settings"] = {"estimator": "ewma", "a_setting_of_the_json_only": 1}
    (out / "summary.json").write_text(json.dumps(summary))
    link = {"up": {"seconds": {"rows": [[0, 10.0, 10.0, 1.0]]}}}
    return {**summary, "link": link, "cloud": {}}


@pytest.mark.parametrize("as_json", [False, True])
def test_demo_prints_the_short_summary_and_the_json_only_when_asked(tmp_path, monkeypatch, as_json):
    from typer.testing import CliRunner

    import bevsplit.demo
    from bevsplit.cli import app

    out = tmp_path / "run"
    monkeypatch.setattr(bevsplit.demo, "run_demo", lambda s, say, progress, **_: _fake_run(out))
    args = ["demo", "--duration", "1", "--out", str(out)] + (["--json"] if as_json else [])
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "frames      3: delivered 3, lost 0" in r.output
    assert "1020.4" in r.output  # the breakdown's mean e2e, whole
    assert "profile's proxy:box-agreement: mean 0.962" in " ".join(r.output.split())
    assert ("a_setting_of_the_json_only" in r.output) is as_json
