"""``bevsplit bench convs`` at a tiny size (the test model), through the real CLI."""

from __future__ import annotations

import json
import math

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
    shapes, deform = backbone_convs(model)
    plain = [m for n, m in model.img_backbone.named_modules()
             if isinstance(m, torch.nn.Conv2d) and ".conv_offset" not in n]  # fmt: skip
    assert sum(shapes.values()) == len(plain)  # each runs once a frame
    assert deform == sum(model.config.stage_blocks[i] for i in range(4)
                         if model.config.stage_with_dcn[i])  # fmt: skip
    assert {c.batch for c in shapes} == {model.config.num_cams}
    assert {c.stage for c in shapes} == {"conv1", "layer1", "layer2", "layer3", "layer4"}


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
