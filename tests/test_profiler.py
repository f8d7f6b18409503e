from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from common.adaptation.profile import load_profile
from common.datasets.fidelity import box_agreement, relative_error
from common.perception.detections import Detections
from common.profiling.profiler import (
    ProfilerError,
    ProfileSettings,
    parse_splits,
    partial_path,
    run_profile,
    wire_bits,
)
from common.wire.fragments import fragment_count

runner = CliRunner()


def _dets(centers, labels, scores):
    n = len(scores)
    return Detections(
        centers=np.asarray(centers, float),
        sizes=np.ones((n, 3)),
        yaw=np.zeros(n),
        velocity=np.zeros((n, 2)),
        scores=np.asarray(scores, float),
        labels=np.asarray(labels, np.int64),
    )


def test_box_agreement():
    ref = _dets([[0, 0, 0], [10, 0, 0], [20, 0, 0]], [0, 1, 2], [0.9, 0.8, 0.7])
    assert box_agreement(ref, ref) == 1.0
    moved = _dets([[0.5, 0, 0], [10, 3, 0], [20, 0, 0]], [0, 1, 5], [0.9, 0.8, 0.7])
    assert box_agreement(ref, moved) == pytest.approx(
        1 / 3
    )  # one within 1 m, one too far, one relabelled
    assert box_agreement(ref, moved, radius_m=5.0) == pytest.approx(2 / 3)
    # each box matches once: two reference boxes at one place, one candidate
    twin = _dets([[0, 0, 0], [0, 0, 0]], [0, 0], [0.9, 0.8])
    assert box_agreement(twin, _dets([[0, 0, 0]], [0], [0.5])) == 0.5
    assert box_agreement(ref, ref, k=1) == 1.0
    assert relative_error(np.ones(4) * 1.1, np.ones(4)) == pytest.approx(0.1)


def test_parse_splits():
    assert parse_splits("1-5,8,12", 16) == [1, 2, 3, 4, 5, 8, 12]
    assert parse_splits("3,1,3", 16) == [1, 3]
    with pytest.raises(ProfilerError, match=r"\[17\] outside 1..16"):
        parse_splits("1,17", 16)
    with pytest.raises(ProfilerError, match="cannot read '5-1'"):
        parse_splits("5-1", 16)
    with pytest.raises(ProfilerError, match="--frames"):
        ProfileSettings(frames=0)
    with pytest.raises(ProfilerError, match="needs --dataroot"):
        ProfileSettings(source="nuscenes")
    with pytest.raises(ProfilerError, match="--accuracy nds needs --checkpoint"):
        ProfileSettings(accuracy="nds")
    with pytest.raises(ProfilerError, match="ground truth"):
        ProfileSettings(accuracy="nds", source="noise", checkpoint="x.pth")


@pytest.fixture(scope="module")
def test_profile(tmp_path_factory):
    out = tmp_path_factory.mktemp("prof") / "p.json"
    r = runner.invoke(app, ["profile", "--model", "test", "--frames", "3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_profile_of_the_test_model(test_profile):
    prof = load_profile(test_profile)
    assert prof.source.kind == "measurement" and "test" in prof.source.model
    assert prof.source.threads == 1 and prof.source.date
    assert prof.source.datagram_bytes == 1400  # the size the payloads' wire bits assume
    assert prof.accuracy_metric.name == "proxy:box-agreement"
    assert [str(c.key) for c in prof.configs] == [
        f"split={k},{q}" for q in ("fp32", "fp16", "fp8") for k in range(1, 6)
    ]
    for c in prof.configs:
        names = [x.name for x in c.components]
        assert names == [
            "backbone",
            "clip",
            "quantize",
            "compression",
            "decompression",
            "head",
            "cpm",
            "c2v",
        ]
        assert all(x.samples == 3 for x in c.components if x.name != "c2v")
        assert c.payload_bits > 0 and c.downlink_payload_bits > 0
        assert 0.0 <= c.accuracy <= 1.0
        assert set(c.fidelity) == {"box_agreement", "bev_relative_error"}
        assert c.peak_memory_mb["vehicle"] > 50 and c.peak_memory_mb["cloud"] > 50
    by = {str(c.key): c for c in prof.configs}
    # payload shrinks with precision at a fixed split
    for k in range(1, 6):
        assert (
            by[f"split={k},fp32"].payload_bits
            > by[f"split={k},fp16"].payload_bits
            > by[f"split={k},fp8"].payload_bits
        )


def test_evaluate_accepts_a_measured_profile(test_profile, tmp_path):
    r = runner.invoke(app, ["evaluate", "--profile", str(test_profile), "--lat-max", "100", "--budget", "0.5",
                            "--no-plots", "--out", str(tmp_path)])  # fmt: skip
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["accuracy_metric"] == "proxy:box-agreement" and s["profile"] == "p"


def test_profile_show_table_and_plot(test_profile, tmp_path):
    png = tmp_path / "f.png"
    r = runner.invoke(app, ["profile", "show", str(test_profile), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert "split=5,fp8" in r.output and "proxy:box-agreement" in r.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    r = runner.invoke(app, ["profile", "show", "paper"])
    assert r.exit_code == 0 and "128.7" in r.output  # the paper's (split 1, FP32) total


def test_resume_continues_where_it_stopped(tmp_path, monkeypatch):
    from common.profiling import profiler as mod

    out = tmp_path / "r.json"
    settings = ProfileSettings(
        model="test", splits=(1, 2), precisions=("fp32", "fp8"), frames=1, warmup=0
    )
    real = mod.Profiler.measure
    calls: list[tuple[int, str]] = []

    def flaky(self, split, precision, tick=None):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append((split, precision))
        return real(self, split, precision, tick)

    monkeypatch.setattr(mod.Profiler, "measure", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_profile(settings, out)
    assert not out.exists() and partial_path(out).exists()
    monkeypatch.setattr(
        mod.Profiler,
        "measure",
        lambda self, s, q, tick=None: (calls.append((s, q)), real(self, s, q, tick))[1],
    )
    prof = run_profile(settings, out, resume=True)
    assert calls == [(1, "fp32"), (2, "fp32"), (1, "fp8"), (2, "fp8")]  # nothing measured twice
    assert [str(c.key) for c in prof.configs] == [
        "split=1,fp32",
        "split=2,fp32",
        "split=1,fp8",
        "split=2,fp8",
    ]
    assert not partial_path(out).exists()
    # a partial file made with other settings is refused
    partial_path(out).write_text(json.dumps({"settings": {"model": "nano"}, "done": []}))
    with pytest.raises(ProfilerError, match="made with other settings"):
        run_profile(settings, out, resume=True)


def test_wire_bits_count_one_header_per_datagram_of_the_given_size():
    assert wire_bits(1370) == (1370 + 30) * 8.0
    assert wire_bits(1371) == (1371 + 60) * 8.0
    assert wire_bits(1371, 8190) == (1371 + 30) * 8.0
    assert wire_bits(200_000, 600) == (200_000 + 30 * fragment_count(200_000, 600)) * 8.0
    with pytest.raises(ProfilerError, match="--datagram-bytes"):
        ProfileSettings(datagram_bytes=30)


def test_the_profile_records_the_datagram_size_its_payloads_assume(tmp_path):
    def run(dgram):
        settings = ProfileSettings(
            model="test", splits=(2,), precisions=("fp16",), frames=1, warmup=0,
            datagram_bytes=dgram,
        )  # fmt: skip
        prof = run_profile(settings, tmp_path / f"d{dgram}.json")
        assert load_profile(tmp_path / f"d{dgram}.json").source.datagram_bytes == dgram
        return prof.configs[0].payload_bits

    big, small = run(1400), run(200)
    assert small > big
    # Both are the wire bits of one and the same frame length, at their own datagram size.
    approx = int(big // 8)
    lengths = [n for n in range(approx - 30 * (approx // 1370 + 2), approx) if wire_bits(n) == big]
    assert lengths and any(wire_bits(n, 200) == small for n in lengths)


def test_cli_errors(tmp_path):
    r = runner.invoke(app, ["profile", "--model", "huge", "--out", str(tmp_path / "x.json")])
    assert r.exit_code == 2 and "--model must be one of" in r.output
    r = runner.invoke(
        app, ["profile", "--model", "test", "--splits", "99", "--out", str(tmp_path / "x.json")]
    )
    assert r.exit_code == 2 and "outside 1..16" in r.output
    r = runner.invoke(
        app, ["profile", "--model", "test", "--device", "cuda", "--out", str(tmp_path / "x.json")]
    )
    assert r.exit_code == 2 and "--device cuda" in r.output
    r = runner.invoke(app, ["profile", "--model", "test"])
    assert r.exit_code == 2 and "--out" in r.output


def test_nuscenes_data_with_proxy_and_with_nds(tmp_path):
    pytest.importorskip("nuscenes")
    import torch
    from nuscenes_fixture import make_nuscenes_dataroot

    from common.perception.model import build_model

    root = tmp_path / "nus"
    make_nuscenes_dataroot(root, num_samples=3)
    base = ["profile", "--model", "test", "--source", "nuscenes", "--dataroot", str(root), "--frames", "2",
            "--warmup", "1", "--splits", "2", "--precisions", "fp16"]  # fmt: skip
    out = tmp_path / "proxy.json"
    r = runner.invoke(app, [*base, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert load_profile(out).accuracy_metric.name == "proxy:box-agreement"
    ckpt = tmp_path / "test.pth"
    torch.save({"state_dict": build_model("test").state_dict()}, ckpt)
    out = tmp_path / "nds.json"
    r = runner.invoke(app, [*base, "--checkpoint", str(ckpt), "--out", str(out)])
    assert r.exit_code == 0, r.output
    prof = load_profile(out)
    assert prof.accuracy_metric.name == "NDS" and prof.source.checkpoint == str(ckpt)
    c = prof.configs[0]
    assert 0.0 <= c.accuracy <= 1.0 and c.fidelity["nds"] == c.accuracy
