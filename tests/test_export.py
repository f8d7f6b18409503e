"""``bevsplit export``: ONNX files of the parts, their I/O, the onnxruntime check, bad input."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from bevsplit import export_cli
from bevsplit.cli import app
from common.compute.parts import PARTS

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
runner = CliRunner()


def _export(request, *args: str):
    cache = request.config.cache.mkdir("onnx")
    return runner.invoke(app, ["export", "--model", "test", "--cache-dir", str(cache), *args])


def test_export_cloud_part_prints_io_and_checks(tmp_path, request):
    out = tmp_path / "t" / "cloud.onnx"
    result = _export(request, "--split", "8", "--part", "cloud", "--out", str(out))
    assert result.exit_code == 0, result.output
    graph = onnx.load(str(out)).graph
    names_in = [i.name for i in graph.input]
    assert names_in == ["x", "c3", "lidar2img", "can_bus", "prev_bev", "shift", "has_prev"]
    assert [o.name for o in graph.output] == ["bev", "cls_logits", "boxes"]
    assert "input  prev_bev: [1, 64, 32]" in result.output
    diff = float(result.output.split("max abs diff ")[1].split()[0])
    assert diff <= export_cli.CHECK_TOL


def test_export_backbone_part_outputs_the_necks_levels(tmp_path, request):
    out = tmp_path / "backbone.onnx"
    result = _export(request, "--split", "8", "--part", "backbone", "--out", str(out))
    assert result.exit_code == 0, result.output
    graph = onnx.load(str(out)).graph
    assert [i.name for i in graph.input] == ["x", "c3"]
    assert [o.name for o in graph.output] == ["level0", "level1", "level2", "level3"]
    diff = float(result.output.split("max abs diff ")[1].split()[0])
    assert diff <= export_cli.CHECK_TOL


def test_export_all_writes_every_split(tmp_path, request):
    result = _export(request, "--all", "--part", "vehicle", "--out", str(tmp_path), "--no-check")
    assert result.exit_code == 0, result.output
    files = sorted(p.name for p in tmp_path.glob("*.onnx"))
    assert files == sorted(f"test-vehicle-s{k}.onnx" for k in range(1, 17))
    outputs = [o.name for o in onnx.load(str(tmp_path / "test-vehicle-s16.onnx")).graph.output]
    assert outputs == ["x", "c3", "c4"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--split", "0", "--out", "x.onnx"], "--split 0: out of range 1..16"),
        (["--split", "2", "--part", "middle", "--out", "x.onnx"], "--part 'middle'"),
        (["--split", "2", "--precision", "int4", "--out", "x.onnx"], "--precision 'int4'"),
        (["--out", "x.onnx"], "give exactly one of --split K and --all"),
    ],
)
def test_export_bad_input_is_one_line(request, args, message):
    result = _export(request, *args)
    assert result.exit_code == 2
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_cli_parts_constant_is_the_modules():
    assert export_cli.PARTS == PARTS
