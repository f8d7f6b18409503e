"""``bevsplit bench compare`` at tiny size: on a recorded run folder (``--run``, no live run), and
live with a 3-second emulated run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.compare_bench import TARGETS, row
from bevsplit.simulation import run_simulation
from bevsplit.simulation_settings import SimSettings

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _recorded(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    run_simulation(SimSettings(duration_s=3.0, out=out, seed=1))
    summary = json.loads((out / "summary.json").read_text())
    summary["level"] = "live"
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def test_bench_compare_on_a_recorded_run(tmp_path):
    run = _recorded(tmp_path)
    out = tmp_path / "sub" / "bench.json"
    r = runner.invoke(
        app, ["bench", "compare", "--run", str(run), "--sim-seeds", "1", "--json", str(out)]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["machine"]["cpus"] >= 1 and doc["targets"] == TARGETS
    (only,) = doc["rows"]
    assert only["frames"] == 30
    # The run's own twin: no difference, so it meets the targets when its prediction is good.
    assert only["violation_diff_pp"] == 0 and only["max_share_diff_pp"] == 0
    assert doc["comparisons"][0]["difference"]["violation_rate"] == 0


def test_row_applies_each_engines_targets():
    base = {
        "run": "r",
        "live": {"frames": 10, "violation_rate": 0.10, "prediction_error_rel": 0.05},
        "simulated": {"violation_rate": 0.13, "prediction_error_rel": 0.04},
        "difference": {"violation_rate": 0.03, "selection": {"a": 0.04, "b": -0.04}},
        "overhead_ms": {"added_to_downlink_delay": 1.0},
    }
    emu = row({**base, "engine": "emulated"})
    assert emu["violation_diff_pp"] == pytest.approx(3.0) and not emu["meets_targets"]
    assert emu["max_share_diff_pp"] == pytest.approx(4.0)
    assert row({**base, "engine": "torch"})["meets_targets"]  # within 5 points
    close = {**base, "difference": {"violation_rate": 0.01, "selection": {"a": 0.11}}}
    assert not row({**close, "engine": "emulated"})["meets_targets"]  # a share 11 points off


def test_bench_compare_refuses_bad_options(tmp_path):
    r = runner.invoke(app, ["bench", "compare", "--engine", "bogus"])
    assert r.exit_code == 2 and "--engine" in r.output
    r = runner.invoke(app, ["bench", "compare", "--run", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "no such folder" in r.output


@pytest.mark.live
def test_bench_compare_live_tiny(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the nodes run this checkout's code
    out = tmp_path / "bench.json"
    r = runner.invoke(
        app,
        ["bench", "compare", "--seeds", "0", "--duration", "3", "--sim-seeds", "1",
         "--out", str(tmp_path / "runs"), "--json", str(out)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    (only,) = json.loads(out.read_text())["rows"]
    assert only["engine"] == "emulated" and only["frames"] >= 20
    assert 0 <= only["live_violation_rate"] <= 1
