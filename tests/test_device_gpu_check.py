"""``scripts/gpu-check.sh`` and its helper (:mod:`bevsplit.gpu_check`): the table beside the paper's
figures, the partial results of a step cut short, the one-line refusal without a device, and the
script's CPU dry path end to end (the test model, a few seconds) so that it does not rot."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bevsplit.gpu_check import PAPER_LABEL, build_rows, diagnose, write_table
from common.adaptation.profile import load_profile, save_profile
from common.profiling.profiler import (
    CLOUD_COMPONENTS,
    VEHICLE_COMPONENTS,
    Measurement,
    ProfileSettings,
    _save_partial,
    build_profile,
    partial_path,
)

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "gpu-check.sh"


def _measurement(split: int, precision: str, base_ms: float) -> Measurement:
    names = VEHICLE_COMPONENTS + CLOUD_COMPONENTS
    return Measurement(
        split=split,
        precision=precision,  # type: ignore[arg-type]
        ms={n: [base_ms + i, base_ms + i + 2] for i, n in enumerate(names)},
        payload_bits=[8e5, 8.2e5],
        cpm_bits=[4e3, 4e3],
        agreement=[1.0, 0.9],
        bev_rel_error=[0.01, 0.02],
        peak_vehicle_mb=100.0,
        peak_cloud_mb=200.0,
        peak_vehicle_device_mb=30.0,
        peak_cloud_device_mb=40.0,
    )


def _base_profile(path: Path) -> None:
    settings = ProfileSettings(model="base", splits=(1, 2), precisions=("fp32", "fp16"))
    done = [_measurement(1, "fp32", 10.0), _measurement(2, "fp16", 20.0)]
    save_profile(build_profile(settings, done, "base"), path)


def test_base_rows_stand_beside_the_papers_figures(tmp_path):
    _base_profile(tmp_path / "base.json")
    paper = load_profile("paper")
    rows, empty = build_rows([tmp_path / "base.json", tmp_path / "tiny.json"], paper)
    assert empty == ["tiny"]
    assert [(r["split"], r["precision"], r["source"] == PAPER_LABEL) for r in rows] == [
        (1, "fp32", False), (1, "fp32", True), (2, "fp16", False), (2, "fp16", True),
    ]  # fmt: skip
    measured, theirs = rows[0], rows[1]
    # measured: the means of the profile; encode = clip + quantize + compression
    assert measured["backbone_ms"] == pytest.approx(11.0)
    assert measured["encode_ms"] == pytest.approx(12.0 + 13.0 + 14.0)
    assert measured["head_ms"] == pytest.approx(16.0)
    assert measured["vehicle_device_mb"] == 30.0 and measured["cloud_device_mb"] == 40.0
    assert measured["v2c_ms"] is None and measured["e2e_ms"] is None
    # the paper's: its own profile's figures for the same configuration
    ref = next(c for c in paper.configs if (c.split, c.precision) == (1, "fp32"))
    assert theirs["backbone_ms"] == ref.component("backbone").mean_ms
    assert theirs["encode_ms"] == ref.component("compression").mean_ms
    assert theirs["v2c_ms"] == ref.component("v2c").mean_ms
    assert theirs["e2e_ms"] == ref.measured_e2e.mean_ms
    assert theirs["payload_kb"] == pytest.approx(ref.payload_bits / 8e3)


def test_a_step_cut_short_contributes_what_it_finished(tmp_path):
    out = tmp_path / "small.json"
    settings = ProfileSettings(model="small", splits=(1, 2), device="cuda")
    _save_partial(partial_path(out), settings, [_measurement(1, "fp32", 5.0)])
    rows = write_table(tmp_path, [out], None)
    assert len(rows) == 1 and rows[0]["model"] == "small" and rows[0]["split"] == 1
    assert rows[0]["source"] == "measured, cuda (partial: step cut short)"
    saved = json.loads((tmp_path / "gpu-check.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows)) and saved["not_measured"] == []
    assert "| small | 1 | fp32 |" in (tmp_path / "gpu-check.md").read_text()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_diagnose_without_a_gpu_says_so_in_one_line():
    out = io.StringIO()
    assert diagnose("cuda", out=out) == 3
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("gpu-check: BEVSPLIT_GPU_CHECK_DEVICE cuda: no CUDA device")
    assert last.endswith("nothing measured")


def test_diagnose_on_the_cpu_states_what_each_precision_computes_in():
    out = io.StringIO()
    assert diagnose("cpu", out=out) == 0
    text = out.getvalue()
    assert f"torch {torch.__version__}" in text
    assert (
        "device cpu: fp32 computes in float32, fp16 computes in float16, fp8 computes in bfloat16"
        in text
    )


def _script(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, "OUT": str(tmp_path), "BEVSPLIT_PYTHON": sys.executable, **env}
    return subprocess.run(
        ["bash", str(SCRIPT), *args], capture_output=True, text=True, env=environ, timeout=480
    )


@pytest.mark.live
def test_the_dry_run_measures_the_test_model_and_writes_the_table(tmp_path):
    res = _script(tmp_path, "--dry-run")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    prof = load_profile(tmp_path / "test.json")
    assert prof.source.device == "cpu"
    table = json.loads((tmp_path / "gpu-check.json").read_text())
    got = {(r["split"], r["precision"]): r for r in table["rows"]}
    assert set(got) == {(1, "fp32"), (2, "fp32"), (1, "fp16"), (2, "fp16")}
    for cfg in prof.configs:
        row = got[(cfg.split, cfg.precision)]
        assert row["backbone_ms"] == pytest.approx(cfg.component("backbone").mean_ms)
        assert row["cloud_ms"] == pytest.approx(cfg.cloud_ms)
    steps = (tmp_path / "steps.txt").read_text()
    assert "diagnose: ok" in steps and "profile test" in steps
    assert "bench engines test (cpu provider): ok" in steps
    engines = json.loads((tmp_path / "engines-test-cpu.json").read_text())
    assert {r["engine"] for r in engines["rows"]} == {"torch", "torch-compiled", "onnx"}
    assert "| test | 1 | fp32 | measured, cpu |" in (tmp_path / "gpu-check.md").read_text()


@pytest.mark.live
def test_the_script_stops_in_one_line_without_the_device_or_the_modules(tmp_path):
    if not torch.cuda.is_available():
        res = _script(tmp_path / "a")
        assert res.returncode == 3
        assert "no CUDA device is available" in res.stdout and "nothing measured" in res.stdout
        assert not (tmp_path / "a" / "base.json").exists()
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\nexec /usr/bin/env -i /bin/sh -c 'echo torch numpy'\n")
    fake.chmod(0o755)
    res = _script(tmp_path / "b", BEVSPLIT_PYTHON=str(fake))
    assert res.returncode == 4
    assert "lacks torch numpy: nothing measured" in res.stdout
    res = _script(tmp_path / "c", "--fast")
    assert res.returncode == 2 and "only --dry-run" in res.stderr
