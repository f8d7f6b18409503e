"""``bevsplit bench engines`` at a tiny size (the test model, one split), through the real CLI."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app

pytest.importorskip("onnxruntime")
runner = CliRunner()


def test_bench_engines_smoke(tmp_path, request):
    out = tmp_path / "sub" / "engines.json"
    cache = request.config.cache.mkdir("onnx")
    args = ["bench", "engines", "--models", "test", "--splits", "2", "--repeats", "2",
            "--no-compile", "--cache-dir", str(cache), "--json", str(out)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    rows = doc["rows"]
    assert {(r["engine"], r["part"]) for r in rows} == {
        (e, p)
        for e in ("torch", "torch-compiled", "onnx")
        for p in ("vehicle", "cloud", "backbone")
    }
    for r in rows:
        assert r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert math.isfinite(r["median_ms"]) and r["median_ms"] > 0
        assert r["max_abs_diff"] is not None and r["max_abs_diff"] <= 1e-4
        assert r["speedup"] > 0
    assert {t["part"] for t in doc["targets"]} == {"vehicle", "cloud"}
    # The bound: torch's cloud over the fastest engine's backbone alone (above any engine's ratio
    # that computes the backbone no faster).
    (cloud,) = [t for t in doc["targets"] if t["part"] == "cloud"]
    fastest_bb = min(r["median_ms"] for r in rows if r["part"] == "backbone")
    torch_cloud = next(
        r["median_ms"] for r in rows if (r["engine"], r["part"]) == ("torch", "cloud")
    )
    assert cloud["bound_vs_torch"] == pytest.approx(torch_cloud / fastest_bb)
    assert len(doc["loadavg_before"]) == 3 and doc["threads"] == 1


def test_bench_engines_refuses_an_unknown_engine(tmp_path):
    result = runner.invoke(app, ["bench", "engines", "--engines", "tensorrt-llm"])
    assert result.exit_code == 2
    assert "--engines: expected some of torch, torch-compiled, onnx" in result.output
