"""``bevsplit simulate``: the live cores on virtual time. Seeded; no sockets, no sleeping."""

from __future__ import annotations

import itertools
import json
import shutil
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.simulation import run_simulation
from bevsplit.simulation_settings import SimSettings


def write_trace(path: Path, steps: list[tuple[float, float]], until: float = 60.0) -> Path:
    """A CSV trace of one row a second: (start s, Mbit/s) steps, each holding until the next (the
    last until ``until``; the link loops the trace after that)."""
    lines = ["time_s,bandwidth_mbps"]
    t_end = until
    for (t0, mbps), nxt in zip(steps, [*steps[1:], (t_end, 0.0)], strict=True):
        t = t0
        while t < nxt[0]:
            lines.append(f"{t:g},{mbps:g}")
            t += 1.0
    path.write_text("\n".join(lines) + "\n")
    return path


def rows(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / "telemetry.jsonl").read_text().splitlines()]


def sim(tmp: Path, name: str, **kw) -> dict:
    return run_simulation(SimSettings(out=tmp / name, **kw))


def test_same_seed_same_files_byte_for_byte_and_the_report_opens(tmp_path):
    out = tmp_path / "run"
    args = ["simulate", "--duration", "5", "--seed", "4", "--loss", "0.01", "--out", str(out)]
    runner = CliRunner()
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    shutil.move(out, tmp_path / "first")
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    names = sorted(p.name for p in out.iterdir())
    assert {"telemetry.jsonl", "summary.json", "report.json", "timeline.png"} <= set(names)
    assert names == sorted(p.name for p in (tmp_path / "first").iterdir())
    for name in names:
        assert (out / name).read_bytes() == (tmp_path / "first" / name).read_bytes(), name
    again = runner.invoke(app, ["report", str(out)])
    assert again.exit_code == 0, again.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "emulated" and summary["level"] == "simulated"
    assert summary["frames"] == 50
    # Another seed, other draws.
    other = sim(tmp_path, "other", duration_s=5, seed=5, loss=0.01)
    assert other["latency_ms"] != summary["latency_ms"]


def test_the_report_of_several_vehicles_reports_each_vehicle_folder_in_order(tmp_path):
    out = tmp_path / "fleet"
    runner = CliRunner()
    args = ["simulate", "--duration", "2", "--vehicles", "2", "--seed", "3", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    assert not (out / "telemetry.jsonl").exists()
    for i in (1, 2):
        (out / f"vehicle-{i}" / "report.json").unlink()
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    wrote = [line for line in res.output.splitlines() if line.startswith("wrote ")]
    assert wrote == [
        f"wrote {out / f'vehicle-{i}'}/report.json and {out / f'vehicle-{i}'}/timeline.png"
        for i in (1, 2)
    ]
    for i in (1, 2):
        report = json.loads((out / f"vehicle-{i}" / "report.json").read_text())
        assert sum(r["frames"] for r in report["breakdown"]) == 20


def test_run_folders_orders_vehicles_by_number_and_says_when_there_is_none(tmp_path):
    from common.reports.run_report import RunReportError, run_folders

    for name in ("vehicle-10", "vehicle-2", "vehicle-1", "notes"):
        (tmp_path / name).mkdir()
        if name != "notes":
            (tmp_path / name / "telemetry.jsonl").write_text("")
    assert [p.name for p in run_folders(tmp_path)] == ["vehicle-1", "vehicle-2", "vehicle-10"]
    assert run_folders(tmp_path / "vehicle-2") == [tmp_path / "vehicle-2"]
    with pytest.raises(RunReportError, match="nor in a vehicle folder under it"):
        run_folders(tmp_path / "notes")
    with pytest.raises(RunReportError, match="no such run folder"):
        run_folders(tmp_path / "missing")
    res = CliRunner().invoke(app, ["report", str(tmp_path / "notes")])
    assert res.exit_code == 2 and "no telemetry in this run folder" in res.output


def test_the_loop_meets_its_period_and_deadlines_on_a_generous_link(tmp_path):
    trace = write_trace(tmp_path / "fast.csv", [(0, 400.0)])
    s = sim(tmp_path, "run", trace=trace, duration_s=10, period_ms=100, lat_max_ms=100)
    r = rows(tmp_path / "run")
    assert s["frames"] == len(r) == 100
    assert s["violations"] == 0 and s["lost"] == 0 and s["delivered"] == 100
    gaps = {round(b["capture_time"] - a["capture_time"], 6) for a, b in itertools.pairwise(r)}
    assert gaps == {0.1}
    assert all(x["e2e_ms"] <= 100 and x["engine"] == "emulated" for x in r)
    assert s["node"]["overruns"] == 0


def test_a_bandwidth_step_changes_the_adaptive_configuration(tmp_path):
    # 60 Mbit/s carries the paper's largest payload (1.05 Mbit) in time; 15 Mbit/s does not.
    trace = write_trace(tmp_path / "step.csv", [(0, 60.0), (10, 15.0)])
    # The oracle knows the trace: what changes is the choice, not the estimator's lag (EWMA
    # follows the step too, over some seconds of late frames).
    sim(tmp_path, "run", trace=trace, duration_s=20, estimator="oracle")
    r = rows(tmp_path / "run")
    t = lambda x: x["capture_time"] - r[0]["capture_time"]  # noqa: E731
    before = [x for x in r if t(x) < 9.0]
    after = [x for x in r if t(x) > 11.0]
    top_before = Counter(x["config"] for x in before).most_common(1)[0][0]
    top_after = Counter(x["config"] for x in after).most_common(1)[0][0]
    assert top_before != top_after
    mean_bytes = lambda xs: sum(x["bytes"] for x in xs) / len(xs)  # noqa: E731
    assert mean_bytes(after) < 0.75 * mean_bytes(before)  # smaller frames
    assert sum(x["violation"] for x in after) / len(after) < 0.1  # it adapted, not failed


def test_loss_and_a_small_queue_lose_frames(tmp_path):
    trace = write_trace(tmp_path / "t.csv", [(0, 25.0)])
    clean = sim(tmp_path, "clean", trace=trace, duration_s=10, mode="static", split=1,
                precision="fp32")  # fmt: skip
    assert clean["lost"] == 0
    lossy = sim(tmp_path, "lossy", trace=trace, duration_s=10, mode="static", split=1,
                precision="fp32", loss=0.02)  # fmt: skip
    assert lossy["lost"] >= 20  # 94 datagrams a frame: most frames lose one
    queued = sim(tmp_path, "queue", trace=trace, duration_s=10, mode="static", split=1,
                 precision="fp32", queue_bytes=30_000)  # fmt: skip
    assert queued["lost"] >= 50  # a 131 kB frame through a 30 kB drop-tail queue
    statuses = Counter(x["status"] for x in rows(tmp_path / "queue"))
    assert statuses["ok"] < 50, statuses


def test_more_workers_serve_more_vehicles(tmp_path):
    trace = write_trace(tmp_path / "fast.csv", [(0, 400.0)])
    kw = dict(trace=trace, duration_s=5, vehicles=8, mode="static", split=1, precision="fp32")
    one = sim(tmp_path, "w1", workers=1, **kw)
    four = sim(tmp_path, "w4", workers=4, **kw)
    assert one["frames"] == four["frames"] == 8 * 50
    assert four["violation_rate"] < 0.05 < 0.5 < one["violation_rate"], (one, four)
    assert four["delivered"] > one["delivered"] or four["violations"] < one["violations"]
    assert (tmp_path / "w4" / "vehicle-8" / "telemetry.jsonl").is_file()


def test_the_command_is_generated_from_its_settings():
    import typer
    import typer.main

    from bevsplit.cli import app

    cmd = typer.main.get_command(app).commands["simulate"]
    params = {p.name: p for p in cmd.params}
    ctx = typer.Context(cmd)
    for field, info in SimSettings.model_fields.items():
        assert field in params, f"no flag for {field}"
        _, text = params[field].get_help_record(ctx)
        assert f"BEVSPLIT_SIMULATE_{field.upper()}" in text.replace("\n", "")
        assert info.description


def test_the_loop_defaults_follow_a_shipped_profile_as_the_demos(tmp_path, monkeypatch):
    """simulate --profile P runs the demo's loop on P (period, bound, estimator); what is given
    (flag or environment) wins; a profile without a loop of its own keeps the paper's."""
    from bevsplit.demo import loop_defaults
    from bevsplit.loop_defaults import PAPER_LOOP

    micro = SimSettings(profile="micro-world-cpu-onnx", out=tmp_path)
    want = loop_defaults("micro-world-cpu-onnx")
    assert (micro.period_ms, micro.lat_max_ms, micro.estimator) == (
        want["period_ms"], want["lat_max_ms"], want["estimator"],
    )  # fmt: skip
    assert micro.period_ms != PAPER_LOOP["period_ms"]
    assert (
        SimSettings(profile="micro-world-cpu-onnx", lat_max_ms=120, out=tmp_path).lat_max_ms == 120
    )
    monkeypatch.setenv("BEVSPLIT_SIMULATE_PERIOD_MS", "500")
    assert SimSettings(profile="micro-world-cpu-onnx", out=tmp_path).period_ms == 500
    monkeypatch.delenv("BEVSPLIT_SIMULATE_PERIOD_MS")
    paper = SimSettings(profile="nano-cpu", out=tmp_path)
    assert (paper.period_ms, paper.estimator) == (PAPER_LOOP["period_ms"], PAPER_LOOP["estimator"])


@pytest.mark.parametrize(
    ("args", "env", "needle"),
    [
        (["--period-ms", "inf"], {}, "--period-ms"),
        (["--vehicles", "0"], {}, "--vehicles"),
        (["--mode", "static"], {}, "--split"),
        ([], {"BEVSPLIT_SIMULATE_DURATION": "3"}, "BEVSPLIT_SIMULATE_DURATION_S"),
        ([], {"BEVSPLIT_SIMULATE_LOSS": "2"}, "BEVSPLIT_SIMULATE_LOSS"),
    ],
)
def test_bad_options_are_one_line_naming_the_option(tmp_path, monkeypatch, args, env, needle):
    from typer.testing import CliRunner

    from bevsplit.cli import app

    for key, value in env.items():
        monkeypatch.setenv(key, value)
    result = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path / "x"), *args])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("simulate: ") and needle in lines[0], lines
    assert not (tmp_path / "x").exists()


def test_one_vehicle_in_a_shared_cell_runs_exactly_as_on_its_own_link(tmp_path):
    kw = dict(duration_s=5, seed=2, loss=0.01, up_jitter_ms=2.0, down_loss=0.01)
    sim(tmp_path, "own", **kw)
    sim(tmp_path, "cell", cell="shared", **kw)
    assert rows(tmp_path / "own") == rows(tmp_path / "cell")
    cell = json.loads((tmp_path / "cell" / "cell.json").read_text())
    assert "round-robin" in cell["sharing"] and set(cell["up"]) == {"1"}
    assert not (tmp_path / "own" / "cell.json").exists()


def test_vehicles_in_a_shared_cell_each_get_a_share_and_adapt_on_it(tmp_path):
    trace = write_trace(tmp_path / "t.csv", [(0, 40.0)])
    kw = dict(trace=trace, duration_s=8, vehicles=4, workers=4, estimator="ewma", seed=1)
    sim(tmp_path, "own", **kw)
    sim(tmp_path, "cell", cell="shared", **kw)
    sim(tmp_path, "again", cell="shared", **kw)
    for i in range(1, 5):  # deterministic, as ever
        name = f"vehicle-{i}/telemetry.jsonl"
        assert (tmp_path / "cell" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()

    def late_samples(name: str, i: int) -> list[float]:
        r = rows(tmp_path / name / f"vehicle-{i}")
        return [x["bw_sample_mbps"] for x in r[40:] if x["bw_sample_mbps"] is not None]

    for i in range(1, 5):
        own, shared = late_samples("own", i), late_samples("cell", i)
        assert own and shared
        # Its own 40 Mbit/s link, or about a quarter of the cell (frame trains see the share).
        assert sum(own) / len(own) > 25.0
        assert 5.0 < sum(shared) / len(shared) < 20.0, sum(shared) / len(shared)
        assert {x["bw_true_mbps"] for x in rows(tmp_path / "cell" / f"vehicle-{i}")} == {10.0}

    # Smaller frames on the share than on a link of one's own.
    def total_bytes(name: str) -> int:
        return sum(
            x["bytes"] for i in range(1, 5) for x in rows(tmp_path / name / f"vehicle-{i}")[40:]
        )

    assert total_bytes("cell") < 0.8 * total_bytes("own")
    # The cell carried no more than its capacity: 40 Mbit/s over the run and its drain.
    cell = json.loads((tmp_path / "cell" / "cell.json").read_text())
    sent = sum(v["delivered_bytes"] for v in cell["up"].values())
    last = max(
        x["capture_time"] for i in range(1, 5) for x in rows(tmp_path / "cell" / f"vehicle-{i}")
    )
    span = last - rows(tmp_path / "cell" / "vehicle-1")[0]["capture_time"] + 2.0
    assert 8 * sent <= 40e6 * span


def test_the_downlink_trace_delays_the_replies(tmp_path):
    kw = dict(duration_s=5, mode="static", split=5, precision="fp8", lat_max_ms=1000)
    fast = write_trace(tmp_path / "fast.csv", [(0, 100.0)])
    slow = write_trace(tmp_path / "slow.csv", [(0, 0.1)])
    sim(tmp_path, "fast", down_trace=fast, **kw)
    sim(tmp_path, "slow", down_trace=slow, **kw)
    sim(tmp_path, "slow2", down_trace=fast, down_budget=0.001, **kw)  # 0.1 Mbit/s again
    f, s, s2 = rows(tmp_path / "fast"), rows(tmp_path / "slow"), rows(tmp_path / "slow2")
    ok = [x for x in s if x["status"] == "ok"]
    assert ok
    cpm_bits = 8 * 600  # a 20-object CPM is more than 600 bytes: 48 ms at 0.1 Mbit/s
    mean = lambda xs: sum(x["e2e_ms"] for x in xs) / len(xs)  # noqa: E731
    assert mean(ok) > mean(f) + cpm_bits / 0.1e6 * 1e3
    assert [x["e2e_ms"] for x in s] == [x["e2e_ms"] for x in s2]


def test_the_telemetry_counts_each_cpm_as_decoding_it_would(tmp_path):
    from common.perception.cpm import decode_cpm

    sim(tmp_path, "run", duration_s=3, vehicles=2, workers=2, cell="shared")
    for i in (1, 2):
        for x in rows(tmp_path / "run" / f"vehicle-{i}"):
            if x["status"] == "ok":
                assert x["cpm_decoded"] is True and x["cpm_objects"] == x["objects"] == 20
    # And a decode of a stamped CPM gives its own time (the template writes it).
    from common.compute.emulated import CpmSizer

    sizer = CpmSizer()
    for t in (1.8e9 + 0.1, 1.8e9 + 777.25):
        (seg,) = sizer.encode(20, 3, t)
        cpm = decode_cpm(seg)
        assert len(cpm.objects) == 20
        assert abs(cpm.reference_time.timestamp() - t) < 1e-3 + 1e-9


def _files(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder by relative path; JSON with the run folder's own path left out."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.suffix == ".json":
                data = data.replace(str(folder).encode(), b"RUN")
            out[str(p.relative_to(folder))] = data
    return out


@pytest.mark.parametrize("seed", [3, 8])
def test_lazy_and_eager_datagrams_give_the_same_files(tmp_path, seed):
    # A small cell whose queues drop most datagrams (the fleet's regime), with loss and jitter
    # on both directions: datagrams made only when accepted and frames tagged only when reached
    # must give what making every datagram and tag gives, file for file, byte for byte.
    kw = dict(
        duration_s=6, vehicles=6, workers=2, cell="shared", queue_bytes=40_000, seed=seed,
        loss=0.02, up_jitter_ms=1.0, down_loss=0.01, down_jitter_ms=0.5, trace_scale=0.5,
    )  # fmt: skip
    run_simulation(SimSettings(out=tmp_path / "lazy", **kw))
    run_simulation(SimSettings(out=tmp_path / "eager", **kw), lazy=False)
    lazy, eager = _files(tmp_path / "lazy"), _files(tmp_path / "eager")
    assert sorted(lazy) == sorted(eager)
    for name in lazy:
        assert lazy[name] == eager[name], name
    # The regime the test is about: queue drops, lost frames and answered frames.
    cell = json.loads((tmp_path / "lazy" / "cell.json").read_text())
    assert sum(v["dropped"]["queue"] for v in cell["up"].values()) > 100
    summary = json.loads((tmp_path / "lazy" / "summary.json").read_text())
    assert summary["lost"] > 0 and summary["delivered"] > 0
