from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from common.adaptation.bandwidth import make_estimator
from common.adaptation.evaluation import (
    DYNAMIC,
    MIN_VIOLATIONS,
    decision_times,
    evaluate,
    static_name,
)
from common.adaptation.latency import lat_total
from common.adaptation.optimizer import opt_par, rank
from common.adaptation.profile import AccuracyMetric, load_profile
from common.adaptation.traces import parse_trace, synth_trace, write_csv

HI, LO = static_name("split=1,fp32"), static_name("split=5,fp8")


@pytest.fixture(scope="module")
def paper():
    return load_profile("paper")


@pytest.fixture(scope="module")
def porto(paper):
    """The default grid over a synthetic trace with the paper's Porto statistics (oracle)."""
    return evaluate(synth_trace(seed=0), paper)


def test_paper_claims_at_100_ms(porto):
    dyn, hi, lo = (porto.row(100, 1.0, p) for p in (DYNAMIC, HI, LO))
    assert dyn.mean_accuracy >= 0.95 * hi.mean_accuracy  # within 5% of (split=1, fp32)
    assert dyn.mean_accuracy >= 1.12 * lo.mean_accuracy  # at least 12% above (split=5, fp8)
    assert dyn.violations <= lo.violations
    assert (
        porto.row(100, 0.5, DYNAMIC).mean_accuracy >= 1.07 * porto.row(100, 0.5, LO).mean_accuracy
    )


def test_paper_claim_at_250_ms(porto):
    assert (
        porto.row(250, 1.0, DYNAMIC).mean_accuracy >= 1.18 * porto.row(250, 1.0, LO).mean_accuracy
    )


def test_selection_shifts_to_accurate_configs_with_budget(porto):
    top2 = ("split=1,fp32", "split=1,fp16")
    share = {b: sum(porto.row(100, b, DYNAMIC).selection[k] for k in top2) for b in (0.2, 0.5, 1.0)}
    assert share[0.2] < share[0.5] < share[1.0]
    for b in (0.2, 0.5, 1.0):
        assert sum(porto.row(100, b, DYNAMIC).selection.values()) == pytest.approx(1.0)


def test_fewest_violations_static_is_split5_fp8_everywhere(porto):
    for lm in porto.lat_max_ms:
        for b in porto.budgets:
            assert porto.row(lm, b, MIN_VIOLATIONS).config == "split=5,fp8"


def test_default_grid_and_rows(porto):
    assert len(porto.lat_max_ms) == 21 and len(porto.budgets) == 20
    assert 100.0 in porto.lat_max_ms and 250.0 in porto.lat_max_ms and 0.5 in porto.budgets
    per_cell = 1 + 15 + 1
    assert len(porto.rows) == 21 * 20 * per_cell


def _naive(trace, profile, lat_max, budget, estimator="oracle", rate_hz=None):
    """The evaluation written as the obvious loop over steps, with the scalar optPar."""
    p = rank(profile.active())
    times = decision_times(trace, rate_hz)
    est = make_estimator(estimator, truth=lambda t: budget * float(trace.rate_at(t)))
    acc, viol = [], 0
    for t in times:
        true_bw = budget * float(trace.rate_at(t))
        c = opt_par(p, est.estimate(t), None, lat_max)
        est.update(true_bw, t)
        acc.append(c.accuracy)
        viol += lat_total(c, true_bw) > lat_max
    return float(np.mean(acc)), viol


@pytest.mark.parametrize("estimator", ["oracle", "last", "ewma", "harmonic", "conservative"])
def test_vectorised_evaluation_equals_the_naive_loop(paper, estimator):
    trace = synth_trace(duration_s=120, seed=3)
    res = evaluate(trace, paper, [60, 100], [0.3, 1.0], estimator=estimator, rate_hz=2.0)
    assert res.steps == 240
    for lm in (60, 100):
        for b in (0.3, 1.0):
            mean_acc, viol = _naive(trace, paper, lm, b, estimator, rate_hz=2.0)
            row = res.row(lm, b, DYNAMIC)
            assert row.mean_accuracy == pytest.approx(mean_acc)
            assert row.violations == viol


def test_oracle_never_violates_more_than_any_static(porto):
    for lm in (60, 100, 150):
        for b in (0.1, 0.5, 1.0):
            dyn = porto.row(lm, b, DYNAMIC).violations
            assert dyn <= porto.row(lm, b, MIN_VIOLATIONS).violations


def test_dead_link_samples_count_as_violations(paper):
    trace = parse_trace("0,30\n1,0\n2,30\n3,0\n")
    res = evaluate(trace, paper, [100], [1.0])
    assert res.row(100, 1.0, DYNAMIC).violations == 2
    assert res.row(100, 1.0, LO).mean_latency_ms is None  # never completes on a dead link


def test_runs_on_all_three_formats(paper, tmp_path):
    mahimahi = "".join(f"{ms}\n" for ms in range(0, 60_000, 1))  # 12 Mbit/s for 60 s
    csv_text = "time_s,bandwidth_mbps\n" + "".join(
        f"{t * 0.5},{20 + 10 * np.sin(t / 5):.3f}\n" for t in range(200)
    )
    gnet = "Timestamp,NetworkMode,DL_bitrate,UL_bitrate\n" + "".join(
        f"2019.12.14_10.16.{t % 60:02d},5G,{(30 + 20 * np.cos(t / 7)) * 1000:.0f},50\n"
        for t in range(120)
    )
    for text, fmt in ((mahimahi, "mahimahi"), (csv_text, "csv"), (gnet, "gnettrack")):
        trace = parse_trace(text)
        assert trace.meta["format"] == fmt
        res = evaluate(trace, paper, [100], [0.5, 1.0])
        assert len(res.rows) == 2 * 17


def test_runs_on_real_5g_traces(paper, shared_dir):
    files = sorted((shared_dir / "traces" / "ucc-5g-driving").glob("*.csv"))[:4]
    assert files
    for f in files:
        res = evaluate(
            __import__("common.adaptation.traces", fromlist=["load_trace"]).load_trace(f),
            paper,
            [100],
            [1.0],
        )
        dyn = res.row(100, 1.0, DYNAMIC)
        assert 0.43 <= dyn.mean_accuracy <= 0.52
        assert dyn.violations <= res.row(100, 1.0, MIN_VIOLATIONS).violations


def test_downlink_payload_over_a_given_downlink_bandwidth(paper):
    # Give every configuration a 100 kbit downlink payload (a CPM): at 1 Mbit/s that is 100 ms
    # instead of the measured C2V time, so latencies grow and violations with them.
    configs = [c.model_copy(update={"downlink_payload_bits": 1e5}) for c in paper.configs]
    prof = paper.model_copy(update={"configs": configs})
    trace = synth_trace(duration_s=200, seed=5)
    base = evaluate(trace, prof, [150], [1.0])
    slow = evaluate(trace, prof, [150], [1.0], down_mbps=1.0)
    lo = static_name("split=5,fp8")
    c = next(x for x in prof.configs if str(x.key) == "split=5,fp8")
    assert slow.row(150, 1.0, lo).mean_latency_ms == pytest.approx(
        base.row(150, 1.0, lo).mean_latency_ms - c.downlink_ms + 100.0
    )
    assert slow.row(150, 1.0, DYNAMIC).mean_accuracy < base.row(150, 1.0, DYNAMIC).mean_accuracy
    assert slow.summary()["downlink_mbps"] == 1.0
    with pytest.raises(ValueError, match="downlink bandwidth"):
        evaluate(trace, prof, [150], [1.0], down_mbps=-1.0)


def test_grid_validation(paper):
    trace = synth_trace(duration_s=10)
    with pytest.raises(ValueError, match="lat_max values must be positive"):
        evaluate(trace, paper, [0], [1.0])
    with pytest.raises(ValueError, match="budgets"):
        evaluate(trace, paper, [100], [-0.5])
    with pytest.raises(ValueError, match="unknown estimator"):
        evaluate(trace, paper, [100], [1.0], estimator="psychic")


runner = CliRunner()


def test_cli_evaluate_writes_summary_csv_and_figures(tmp_path):
    trace = tmp_path / "t.csv"
    write_csv(synth_trace(duration_s=60, seed=1), trace)
    out = tmp_path / "out"
    args = ["evaluate", "--trace", str(trace), "--lat-max", "80", "--lat-max", "100",
            "--budget", "0.5", "--budget", "1.0", "--estimator", "harmonic", "--out", str(out)]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["profile"] == "paper" and summary["estimator"] == "harmonic"
    assert summary["trace"]["duration_s"] == 60.0 and "mean_mbps" in summary["trace"]
    policies = {row["policy"] for row in summary["rows"]}
    assert {
        "dynamic",
        "static-min-violations",
        "static:split=1,fp32",
        "static:split=5,fp8",
    } <= policies
    assert summary["accuracy_metric"] == "NDS"
    row = summary["rows"][0]
    assert set(row) >= {
        "lat_max_ms",
        "budget",
        "policy",
        "mean_accuracy",
        "mean_nds",
        "violations",
        "violation_rate",
        "selection",
    }
    # mean_nds: the deprecated alias of mean_accuracy, the same value in every row
    assert all(r["mean_nds"] == r["mean_accuracy"] for r in summary["rows"])
    with (out / "summary.csv").open(newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == len(summary["rows"])
    assert {"mean_accuracy", "mean_nds"} <= set(csv_rows[0])
    for got, want in zip(csv_rows, summary["rows"], strict=True):
        assert got["policy"] == want["policy"]
        assert float(got["mean_accuracy"]) == pytest.approx(want["mean_accuracy"])
        assert got["mean_nds"] == got["mean_accuracy"]
    for png in ("selection.png", "accuracy_violations.png", "gain.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_cli_evaluate_with_a_profile_file_and_onboard(tmp_path, paper):
    prof = tmp_path / "p.json"
    prof.write_text(paper.to_json())
    r = runner.invoke(app, ["evaluate", "--profile", str(prof), "--enable-onboard", "--lat-max", "300",
                            "--budget", "0.01", "--no-plots", "--out", str(tmp_path / "o")])  # fmt: skip
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "o" / "summary.json").read_text())["rows"]
    dyn = next(x for x in rows if x["policy"] == "dynamic")
    # 1% of the bandwidth: onboard wins; fp16 (262.7 ms, NDS 0.52) is the best within 300 ms
    assert dyn["selection"]["onboard,fp16"] > 0.5


def test_mean_nds_is_a_deprecated_alias_of_mean_accuracy(porto):
    for row in porto.rows[:50]:
        assert row.mean_nds == row.mean_accuracy
        assert row.as_row()["mean_nds"] == row.as_row()["mean_accuracy"] == row.mean_accuracy


def test_a_proxy_profile_states_its_metric_beside_mean_accuracy(paper, tmp_path):
    proxy = paper.model_copy(update={"accuracy_metric": AccuracyMetric(name="proxy:box-agreement")})
    res = evaluate(synth_trace(duration_s=20, seed=1), proxy, [100], [1.0])
    summary = res.summary()
    assert summary["accuracy_metric"] == "proxy:box-agreement"
    row = res.row(100, 1.0, DYNAMIC)
    assert 0.43 <= row.mean_accuracy <= 0.52


def test_cli_bad_inputs_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,bandwidth_mbps\n0,1\n1,x\n")
    r = runner.invoke(app, ["evaluate", "--trace", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "bad.csv:3: bandwidth is not a number" in r.output
    badp = tmp_path / "p.json"
    badp.write_text("{}")
    r = runner.invoke(app, ["evaluate", "--profile", str(badp), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "format: expected 'bevsplit-profile'" in r.output


def test_cli_trace_tools(tmp_path):
    out = tmp_path / "s.csv"
    r = runner.invoke(app, ["trace", "synth", "--out", str(out), "--duration", "30", "--seed", "4"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["trace", "stats", str(out), "--json"])
    stats = json.loads(r.output)
    assert stats["samples"] == 30 and stats["mean_mbps"] == pytest.approx(25.8, abs=1e-3)
    mm = tmp_path / "m.trace"
    mm.write_text("".join(f"{ms}\n" for ms in range(1, 5001)))
    conv = tmp_path / "m.csv"
    r = runner.invoke(app, ["trace", "convert", str(mm), str(conv)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["trace", "stats", str(conv), "--json"])
    assert json.loads(r.output)["mean_mbps"] == pytest.approx(12.0, rel=1e-3)
