"""``bevsplit profile --engine``: a profile measured on the onnx engine."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from common.adaptation.profile import load_profile
from common.profiling.profiler import ProfilerError, ProfileSettings

pytest.importorskip("onnxruntime")
runner = CliRunner()


def test_profile_on_the_onnx_engine(tmp_path, monkeypatch, request):
    monkeypatch.setenv("BEVSPLIT_ONNX_CACHE", str(request.config.cache.mkdir("onnx")))
    out = tmp_path / "onnx-test.json"
    args = ["profile", "--model", "test", "--engine", "onnx", "--splits", "2,8", "--source", "noise",
            "--precisions", "fp32,fp8", "--frames", "2", "--warmup", "0", "--out", str(out)]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    prof = load_profile(out)
    assert "onnx engine" in prof.source.model
    # What it computed in is the engine's (float32, rounded for the wire), not eager torch's.
    assert "fp32, fp8 in float32 on the onnx engine" in prof.source.description
    assert "float8_e4m3fn" in prof.source.description
    keys = {(c.split, c.precision) for c in prof.configs if c.mode == "hybrid"}
    assert keys == {(2, "fp32"), (8, "fp32"), (2, "fp8"), (8, "fp8")}
    for c in prof.configs:
        # The onnx engine's fp32 detections are the torch reference's: full agreement.
        if c.precision == "fp32":
            assert c.accuracy == pytest.approx(1.0)


def test_profile_refuses_an_unknown_engine():
    with pytest.raises(ProfilerError, match="--engine must be one of torch, onnx, torch-compiled"):
        ProfileSettings(engine="tensorflow")


def test_profile_with_a_cloud_engine_of_its_own(tmp_path, monkeypatch, request):
    monkeypatch.setenv("BEVSPLIT_ONNX_CACHE", str(request.config.cache.mkdir("onnx")))
    out = tmp_path / "mixed.json"
    args = ["profile", "--model", "test", "--engine", "onnx", "--cloud-engine", "torch-compiled",
            "--splits", "3", "--precisions", "fp16", "--frames", "1", "--warmup", "0",
            "--out", str(out)]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    prof = load_profile(out)
    assert "onnx engine on the vehicle, torch-compiled in the cloud" in prof.source.model
    assert any("engines: vehicle onnx, cloud torch-compiled" in n for n in prof.notes)


def test_shipped_profile_of_the_fastest_engines():
    prof = load_profile("nano-cpu-onnx")
    assert prof.source.kind == "measurement" and prof.source.threads == 1
    assert "onnx engine" in prof.source.model
    # What it computed in is the engine's (float32, rounded for the wire), not eager torch's.
    assert "fp32, fp16, fp8 in float32 on the onnx engine" in prof.source.description
    assert "float8_e4m3fn" in prof.source.description
    assert any(n.startswith("engines: vehicle onnx, cloud onnx;") for n in prof.notes)
    keys = {(c.split, c.precision) for c in prof.configs if c.mode == "hybrid"}
    assert keys == {(k, q) for k in range(1, 6) for q in ("fp32", "fp16", "fp8")}
    assert any(n.startswith("measured with: bevsplit profile") for n in prof.notes)
