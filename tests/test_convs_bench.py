"""``bevsplit bench convs`` at a tiny size (the test model), through the real CLI."""

from __future__ import annotations

import json
import math
from collections import Counter

import pytest
import torch
from typer.testing import CliRunner

from bevsplit.benchmarks.convs import ConvShape, backbone_convs
from bevsplit.cli import app
from common.perception.model import build_model

pytest.importorskip("onnxruntime")
runner = CliRunner()


def test_conv_shape_sizes_match_a_real_convolution():
    c = ConvShape("layer1", 8, 12, 3, 2, 1, 2, 2, batch=3, height=17, width=10)
    conv = torch.nn.Conv2d(8, 12, 3, stride=2, padding=1, dilation=2, groups=2)
    y = conv(torch.zeros(3, 8, 17, 10))
    assert tuple(y.shape[2:]) == c.out_size()
    assert c.gflop() == pytest.approx(2 * 12 * 4 * 9 * y.shape[2] * y.shape[3] * 3 / 1e9)
    assert not c.winograd_applies()
    assert ConvShape("layer1", 8, 8, 3, 1, 1, 1, 1, 1, 4, 4).winograd_applies()


def test_backbone_convs_counts_every_convolution_the_backbone_runs():
    model = build_model("test")
    runs, deform = backbone_convs(model)
    plain = [m for n, m in model.img_backbone.named_modules()
             if isinstance(m, torch.nn.Conv2d) and not n.endswith("conv_offset")]  # fmt: skip
    assert len(runs) == len(plain)  # each runs once a frame
    assert deform == sum(model.config.stage_blocks[i] for i in range(4)
                         if model.config.stage_with_dcn[i])  # fmt: skip
    assert {c.batch for _, c in runs} == {model.config.num_cams}
    assert {c.stage for _, c in runs} == {"conv1", "layer1", "layer2", "layer3", "layer4"}
    # unit 0 is the stem (one convolution), then every block has its convolutions
    units = Counter(u for u, _ in runs)
    assert units[0] == 1 and set(units) == set(range(model.num_blocks + 1))
    assert [c.stage for u, c in runs if u == 0] == ["conv1"]


def test_bench_convs_smoke(tmp_path):
    out = tmp_path / "sub" / "convs.json"
    result = runner.invoke(
        app, ["bench", "convs", "--models", "test", "--repeats", "1", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    rows, (total,) = doc["rows"], doc["totals"]
    assert sum(r["count"] for r in rows) == total["convs"]
    for r in doc["detail"]:
        algos = r["algorithms"]
        assert {"onnx", "torch", "gemm"} <= set(algos)
        assert ("winograd" in algos) == (r["conv"].endswith("3x3/1") and doc["nnpack"]), (
            r
        )  # the test model's 3x3 convolutions are ungrouped and undilated
        for name, a in algos.items():
            assert math.isfinite(a["ms"]) and a["ms"] > 0 and a["gflops"] > 0
            if name != "gemm":  # every algorithm computes the convolution
                assert a["rel_err"] <= 1e-4, (name, r["conv"], a["rel_err"])
        assert r["fastest"] in algos and r["fastest"] != "gemm"
    assert 0 < total["best_total_ms"] <= total["onnx_total_ms"]
    # per split: the vehicle's and the cloud's convolutions are the backbone's, split in two
    parts = {(p["split"], p["part"]): p for p in doc["splits"]}
    assert set(parts) == {(k, part) for k in (3, 8) for part in ("vehicle", "cloud")}
    for k in (3, 8):
        v, c = parts[(k, "vehicle")], parts[(k, "cloud")]
        assert v["convs"] + c["convs"] == total["convs"]
        assert v["onnx_ms"] + c["onnx_ms"] == pytest.approx(total["onnx_total_ms"])
        assert v["best_ms"] + c["best_ms"] == pytest.approx(total["best_total_ms"])
        assert v["gain_vs_onnx"] >= 1.0 and c["gain_vs_onnx"] >= 1.0
    assert parts[(3, "vehicle")]["convs"] < parts[(8, "vehicle")]["convs"]
    assert total["gain_vs_onnx"] >= 1.0
    assert 0 <= total["winograd_share_of_onnx"] < 1


def test_bench_convs_refuses_an_unknown_algorithm():
    result = runner.invoke(app, ["bench", "convs", "--algorithms", "fft"])
    assert result.exit_code == 2
    assert "--algorithms: expected some of onnx, torch, winograd, gemm" in result.output


def test_bench_convs_with_an_algorithm_that_applies_to_some_convolutions_only(tmp_path):
    out = tmp_path / "convs.json"
    args = ["bench", "convs", "--models", "test", "--algorithms", "winograd,gemm",
            "--repeats", "1", "--json", str(out)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    if not doc["nnpack"]:
        pytest.skip("this torch has no NNPACK")
    by_kind = {r["conv"].endswith("3x3/1"): r for r in doc["rows"]}
    assert by_kind[True]["fastest"] == "winograd"
    assert by_kind[False]["fastest"] is None  # a 1x1: only the GEMM reference, no convolution
    assert "gain_vs_onnx" not in doc["totals"][0]


def test_bench_convs_refuses_an_unknown_model():
    result = runner.invoke(app, ["bench", "convs", "--models", "nano,huge"])
    assert result.exit_code == 2
    assert "--models: unknown model 'huge'" in result.output


def test_bench_convs_refuses_a_split_with_no_cloud_convolutions():
    result = runner.invoke(app, ["bench", "convs", "--models", "test", "--splits", "3,16"])
    assert result.exit_code == 2
    assert "--splits: [16] outside 1..15 for test" in result.output
