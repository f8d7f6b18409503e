"""``bevsplit compare``: a live run folder against its simulation.

The fast tests use a recorded run folder made by the simulator and relabelled as live (its
settings are the vehicle's names, no ``trace_t0``: offset 0): its twin is the same run, so every
difference must be exactly zero; and hand-made telemetry whose figures are known. The ``live``
test runs the three nodes for a few seconds with the emulated engine and compares.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.compare import (
    CompareError,
    compare_run,
    difference,
    fixed_overhead_ms,
    load_run,
    mean_metrics,
    measured_profile,
    metrics,
    overhead_model,
)
from bevsplit.simulation import run_simulation
from bevsplit.simulation_settings import SimSettings
from common.adaptation.profile import load_profile
from common.adaptation.traces import rotated, synth_trace

PAPER = load_profile("paper")


def _recorded(tmp_path: Path, **kw) -> Path:
    """A 4-s simulated run at 10 Hz, relabelled as a live one."""
    out = tmp_path / "run"
    run_simulation(SimSettings(duration_s=4.0, out=out, seed=3, **kw))
    summary = json.loads((out / "summary.json").read_text())
    summary["level"] = "live"
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def _rec(config: str, **kw) -> dict:
    base = {"config": config, "capture_time": 0.0, "violation": False, "lost": False}
    return {**base, **kw}


# ----------------------------------------------------------------------------- the run's twin


def test_a_run_compared_with_itself_differs_by_nothing(tmp_path):
    run = _recorded(tmp_path)
    result = compare_run(run, seeds=1)
    assert set(result) >= {"live", "simulated", "difference"}
    for side in ("live", "simulated"):
        assert 0 <= result[side]["violation_rate"] <= 1
        assert sum(result[side]["selection"].values()) == pytest.approx(1.0)
    # Same trace, offset 0, same settings and seed: the twin is the run itself.
    assert result["simulated"]["selection"] == result["live"]["selection"]
    assert result["simulated"]["violation_rate"] == result["live"]["violation_rate"]
    assert all(v == 0 for v in result["difference"]["selection"].values())
    assert result["overhead_ms"]["added_to_downlink_delay"] == pytest.approx(0.0, abs=1e-9)
    assert result["live"]["frames"] == 40


def test_difference_is_simulated_minus_live_of_the_seed_mean(tmp_path):
    run = _recorded(tmp_path)
    result = compare_run(run, seeds=2, overhead=False)
    assert result["seeds"] == [3, 4]
    per_seed = []
    for seed in (3, 4):  # recompute the simulated side from the files it wrote
        lines = (run / "compare" / f"seed-{seed}" / "telemetry.jsonl").read_text().splitlines()
        per_seed.append(metrics([json.loads(x) for x in lines], PAPER))
    vr = np.mean([m["violation_rate"] for m in per_seed])
    assert result["simulated"]["violation_rate"] == pytest.approx(vr)
    assert result["difference"]["violation_rate"] == pytest.approx(
        vr - result["live"]["violation_rate"]
    )
    keys = set(per_seed[0]["selection"]) | set(per_seed[1]["selection"])
    for k in keys:
        share = np.mean([m["selection"].get(k, 0.0) for m in per_seed])
        assert result["simulated"]["selection"][k] == pytest.approx(share)
        live = result["live"]["selection"].get(k, 0.0)
        assert result["difference"]["selection"][k] == pytest.approx(share - live)


def test_the_offset_shifts_the_trace_the_twin_replays(tmp_path):
    run = _recorded(tmp_path)
    summary = json.loads((run / "summary.json").read_text())
    lines = (run / "telemetry.jsonl").read_text().splitlines()
    first = min(json.loads(x)["capture_time"] for x in lines)
    summary["settings"]["trace_t0"] = first - 7.5  # the link ran 7.5 s before the vehicle
    (run / "summary.json").write_text(json.dumps(summary))
    assert load_run(run).offset_s == pytest.approx(7.5)
    compare_run(run, seeds=1, overhead=False)
    sim = [json.loads(x) for x in (run / "compare/seed-3/telemetry.jsonl").read_text().splitlines()]
    trace = load_run(run).trace
    for r in sim[:10]:
        t = r["capture_time"] - sim[0]["capture_time"]
        assert r["bw_true_mbps"] == pytest.approx(trace.rate_at(t + 7.5, loop=True))


# ---------------------------------------------------------------------------------- figures


def test_metrics_count_a_lost_frame_once_and_share_selection():
    recs = [
        _rec("split=1,fp16", e2e_ms=90.0, predicted_ms=100.0, local_ms=1, upload_ms=1, cloud_ms=1),
        _rec("split=1,fp16", e2e_ms=110.0, predicted_ms=100.0, violation=True),
        _rec("split=5,fp8", violation=True, lost=True),
        _rec("split=5,fp8", e2e_ms=50.0, predicted_ms=40.0),
    ]
    m = metrics(recs, PAPER)
    assert m["violation_rate"] == 0.5  # one violated, one violated and lost
    assert m["lost"] == 1 and m["violations"] == 2
    assert m["selection"] == {"split=1,fp16": 0.5, "split=5,fp8": 0.5}
    acc = {str(c.key): c.accuracy for c in PAPER.configs}
    assert m["mean_accuracy"] == pytest.approx((acc["split=1,fp16"] + acc["split=5,fp8"]) / 2)
    assert m["prediction_error_rel"] == pytest.approx(np.mean([10 / 90, 10 / 110, 10 / 50]))
    assert m["by_config"]["split=1,fp16"]["mean_e2e_ms"] == 100.0
    assert m["by_config"]["split=5,fp8"]["mean_abs_prediction_error_ms"] == 10.0
    assert fixed_overhead_ms(recs) == pytest.approx(87.0)


def test_mean_metrics_and_difference_treat_a_missing_share_as_zero():
    a = {"violation_rate": 0.2, "selection": {"x": 1.0}, "by_config": {"x": {"mean_e2e_ms": 10.0}}}
    b = {"violation_rate": 0.4, "selection": {"y": 1.0}, "by_config": {"y": {"mean_e2e_ms": 30.0}}}
    m = mean_metrics([a, b])
    assert m["violation_rate"] == pytest.approx(0.3)
    assert m["selection"] == {"x": 0.5, "y": 0.5}
    assert m["by_config"]["x"]["mean_e2e_ms"] == 10.0  # over the seeds that chose it
    d = difference(a, m)
    assert d["selection"] == {"x": -0.5, "y": 0.5}
    assert d["violation_rate"] == pytest.approx(0.1)
    assert d["by_config"]["x"]["mean_e2e_ms"] == 0.0 and d["by_config"]["y"]["mean_e2e_ms"] is None


def test_overhead_model_matches_the_live_mean_and_variance():
    rng = np.random.default_rng(0)
    sim = list(10.0 + rng.normal(0, 0.2, 5000))
    live = list(14.0 + rng.normal(0, 1.5, 5000))
    m = overhead_model(live, sim)
    # A uniform jitter [0, J] adds J/2 to the mean and J^2/12 to the variance.
    mean = np.mean(sim) + m["delay_ms"] + m["jitter_ms"] / 2
    var = np.var(sim) + m["jitter_ms"] ** 2 / 12
    assert mean == pytest.approx(np.mean(live))
    assert var == pytest.approx(np.var(live))
    # A live run faster than the model adds nothing; the delay never goes negative.
    assert overhead_model(sim, live) == {"delay_ms": 0.0, "jitter_ms": 0.0}
    wide = overhead_model(list(10.5 + rng.normal(0, 5, 5000)), sim)
    assert wide["delay_ms"] == 0.0 and wide["jitter_ms"] == pytest.approx(2 * (0.5), abs=0.3)


def test_measured_profile_takes_the_runs_stage_times():
    recs = [
        _rec("split=1,fp16", head_ms=h, backbone_ms=b, e2e_ms=1.0, bytes=1000)
        for h, b in ((10.0, 1.0), (14.0, 3.0))
    ]
    p = measured_profile(PAPER, recs)
    c = next(c for c in p.configs if str(c.key) == "split=1,fp16")
    orig = next(c for c in PAPER.configs if str(c.key) == "split=1,fp16")
    assert c.component("head").mean_ms == 12.0 and c.component("head").std_ms == 2.0
    assert c.component("backbone").mean_ms == 2.0
    assert c.payload_bits == 8000
    assert c.accuracy == orig.accuracy
    other = next(c for c in p.configs if str(c.key) == "split=5,fp8")
    assert other == next(c for c in PAPER.configs if str(c.key) == "split=5,fp8")


def test_rotated_trace_is_the_trace_seen_from_the_offset():
    t = synth_trace(duration_s=20, seed=4)
    x = np.arange(0, 45, 0.05) + 0.0137  # off the samples' edges (float rounding there)
    for off in (0.0, 3.0, 3.25, 19.9, 27.5):
        r = rotated(t, off)
        assert r.duration_s == pytest.approx(t.duration_s)
        assert np.array_equal(r.rate_at(x, loop=True), t.rate_at(x + off, loop=True))


# ------------------------------------------------------------------------------------ errors


def test_not_a_run_folder_is_one_clear_error(tmp_path):
    with pytest.raises(CompareError, match="no such folder"):
        load_run(tmp_path / "missing")
    with pytest.raises(CompareError, match=r"not a run folder \(no summary\.json\)"):
        load_run(tmp_path)
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "telemetry.jsonl").write_text("")
    with pytest.raises(CompareError, match="no vehicle settings"):
        load_run(tmp_path)
    (tmp_path / "summary.json").write_text('{"level": "simulated", "settings": {}}')
    with pytest.raises(CompareError, match="a simulated run"):
        load_run(tmp_path)
    (tmp_path / "summary.json").write_text("[1")
    with pytest.raises(CompareError, match=r"summary\.json:1:\d+: not valid JSON"):
        load_run(tmp_path)


def test_a_run_without_its_trace_is_refused(tmp_path):
    run = _recorded(tmp_path)
    (run / "trace.csv").unlink()
    with pytest.raises(CompareError, match=r"no trace\.csv"):
        load_run(run)


def test_cli_writes_the_json_and_refuses_bad_input(tmp_path):
    run = _recorded(tmp_path)
    out = tmp_path / "cmp.json"
    r = CliRunner().invoke(app, ["compare", str(run), "--json", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert {"live", "simulated", "difference"} <= set(doc)
    assert "violation rate" in r.output and "share split=" in r.output
    r = CliRunner().invoke(app, ["compare", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "compare:" in r.output and "no such folder" in r.output
    r = CliRunner().invoke(app, ["compare", str(run), "--seeds", "0"])
    assert r.exit_code == 2 and "--seeds" in r.output
    r = CliRunner().invoke(app, ["compare", str(run), "--engine-profile", "bogus"])
    assert r.exit_code == 2 and "--engine-profile" in r.output


# -------------------------------------------------------------------------------------- live


@pytest.mark.live
def test_compare_a_short_live_emulated_run(tmp_path):
    from bevsplit.demo import demo_settings, run_demo

    out = tmp_path / "live"
    s = demo_settings(profile="paper", engine="emulated", duration_s=4.0, out=out, seed=5)
    run_demo(s, say=lambda *_: None)
    demo = json.loads((out / "demo.json").read_text())
    assert demo["trace_t0"] is not None and demo["engine"] == "emulated"
    result = compare_run(out, seeds=2)
    live, sim = result["live"], result["simulated"]
    assert live["frames"] >= 30 and sim["frames"] >= 30  # 10 Hz for 4 s
    assert result["trace_offset_s"] > 0  # the link started before the vehicle
    assert result["overhead_ms"]["live"] > 0
    assert abs(result["difference"]["frames"]) <= 3
    shutil.rmtree(out / "compare")
