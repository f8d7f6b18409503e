"""``bevsplit compare``'s overhead model (:mod:`bevsplit.compare_model`): the live values it
measures, the simulated parts that draw from them, and that compare recovers an overhead injected
into a recorded run."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bevsplit.cli import app
from bevsplit.compare import compare_run, datagram_accounting, load_run, simulate_run
from bevsplit.compare_model import (
    DelayedVehicleEngine,
    ExtraDelayModel,
    apply_overhead,
    extra_delays,
    first_datagram_delays,
    round_trip_rests,
    send_gaps,
)
from bevsplit.simulation import Simulation, run_simulation
from bevsplit.simulation_settings import SimSettings
from common.adaptation.profile import load_profile
from common.wire.link_model import LinkConfig, LinkModel, RateSchedule

PAPER = load_profile("paper")


def _frame(**kw) -> dict:
    base = {
        "config": "split=1,fp16", "capture_time": 0.0, "lost": False, "fallback": False,
        "e2e_ms": 90.0, "local_ms": 20.0, "upload_ms": 40.0, "cloud_ms": 15.0,
        "residence_ms": 15.5, "network_ms": 14.0,
    }  # fmt: skip
    return {**base, **kw}


def test_send_gap_and_round_trip_rest_split_the_overhead():
    recs = [
        _frame(),
        _frame(e2e_ms=95.0, network_ms=16.0),
        _frame(lost=True),
        _frame(fallback=True),
        _frame(network_ms=None),
    ]
    # e2e - network - residence - upload - local; network + residence - cloud
    assert send_gaps(recs) == pytest.approx([0.5, 3.5])
    assert round_trip_rests(recs) == pytest.approx([14.5, 16.5])
    # together they are the whole overhead e2e - local - upload - cloud
    for g, r, f in zip(send_gaps(recs), round_trip_rests(recs), recs, strict=False):
        assert g + r == pytest.approx(f["e2e_ms"] - f["local_ms"] - f["upload_ms"] - f["cloud_ms"])


def test_extra_delays_pair_cycles_and_never_go_negative():
    live = [_frame(network_ms=n) for n in (14.0, 20.0, 13.0)] + [_frame(lost=True)]
    sim = [_frame(network_ms=n) for n in (12.0, 12.0, 14.0)] + [_frame(network_ms=10.0)]
    assert list(extra_delays(live, sim)) == pytest.approx([2.0, 8.0, 0.0])
    assert list(extra_delays(live[:1], [_frame(lost=True)])) == []


def _schedule() -> RateSchedule:
    return RateSchedule.fixed(10.0)


def test_extra_delay_model_adds_a_draw_to_every_delivery_in_order():
    cfg = LinkConfig(schedule=_schedule(), delay_s=0.005, queue_limit_bytes=None)
    draws = np.array([0.001, 0.004])
    m = ExtraDelayModel(cfg, draws, np.random.default_rng(1))
    base = LinkModel(cfg)
    got, plain = [], []
    for i in range(200):
        now = i * 0.002
        got.append(m.offer(1000, now).delivery_s)
        plain.append(base.offer(1000, now).delivery_s)
    extra = np.array(got) - np.array(plain)
    assert np.all(np.diff(got) >= 0)  # in order
    # each extra is a draw, or what keeps the order after a larger draw
    assert np.all(extra >= 0.001 - 1e-12) and np.all(extra <= 0.004 + 1e-12)
    assert np.isclose(extra, 0.004).sum() > 50 and np.isclose(extra, 0.001).sum() > 20
    for bad in (np.array([]), np.array([-0.001]), np.array([np.nan])):
        with pytest.raises(ValueError, match="extra delays"):
            ExtraDelayModel(cfg, bad, np.random.default_rng(0))


def test_extra_delay_after_idle_delays_only_the_first_datagram_of_a_train():
    cfg = LinkConfig(schedule=_schedule(), delay_s=0.005, queue_limit_bytes=None)
    m = ExtraDelayModel(cfg, np.array([0.001]), np.random.default_rng(0), after_idle=True)
    base = LinkModel(cfg)
    for start in (0.0, 1.0):  # two trains of 10 back-to-back datagrams (0.8 ms each at 10 Mbit/s)
        got = [m.offer(1000, start).delivery_s for _ in range(10)]
        plain = [base.offer(1000, start).delivery_s for _ in range(10)]
        assert got[0] == pytest.approx(plain[0] + 0.001)
        assert got[1] == pytest.approx(plain[0] + 0.001)  # in order behind it (0.8 ms later)
        assert got[2:] == pytest.approx(plain[2:])  # the rest as the link has them
        assert (got[-1] - got[0]) == pytest.approx(plain[-1] - plain[0] - 0.001)


def test_first_datagram_delay_is_the_trains_shortfall_against_the_trace():
    # sample 2 % above the trace over a 40 ms train: stamped 0.8 ms late
    ok = _frame(fragments=30, bw_sample_mbps=20.4, bw_true_mbps=20.0, capture_time=100.2)
    edge = {**ok, "capture_time": 100.95}  # the train runs into the next second of the trace
    one = {**ok, "fragments": 1}
    assert first_datagram_delays([ok, edge, one], lambda t: t - 90.0) == pytest.approx([0.8])


@dataclass(frozen=True)
class _Res:
    frame: bytes
    timings: dict
    duration_s: float


class _Engine:
    name = "emulated"

    def encode(self, **kw):
        return _Res(b"x", {"backbone": 10.0}, 0.010)


def test_delayed_engine_sends_later_with_the_same_timed_stages():
    e = DelayedVehicleEngine(_Engine(), [2.0, 2.0], np.random.default_rng(0))
    res = e.encode(seq=1)
    assert res.duration_s == pytest.approx(0.012) and res.timings == {"backbone": 10.0}
    assert e.name == "emulated"  # the rest is the wrapped engine's
    with pytest.raises(ValueError, match="send gaps"):
        DelayedVehicleEngine(_Engine(), [], np.random.default_rng(0))


def _sim(tmp_path: Path, name: str, seed: int = 3) -> Simulation:
    s = SimSettings(duration_s=4.0, out=tmp_path / name, seed=seed)
    return Simulation(s, PAPER, RateSchedule.fixed(30.0))


def _telemetry(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / "telemetry.jsonl").read_text().splitlines()]


def test_apply_overhead_reaches_the_simulated_vehicle_and_downlink(tmp_path):
    plain = _sim(tmp_path, "plain")
    plain.run()
    plain.finish()
    sim = _sim(tmp_path, "loaded")
    apply_overhead(sim, seed=3, extra_ms=np.array([3.0]), gaps_ms=[2.0], first_ms=[0.5])
    sim.run()
    sim.finish()
    a, b = _telemetry(tmp_path / "plain"), _telemetry(tmp_path / "loaded")
    assert len(a) == len(b) == 40
    assert send_gaps(a) == pytest.approx([0.0] * len(send_gaps(a)), abs=1e-3)  # UNIX-time floats
    assert send_gaps(b) == pytest.approx([2.0] * len(send_gaps(b)), abs=1e-3)
    # the downlink's extra 3 ms and the first datagram's 0.5 ms show in the rest of the round
    # trip of every reply; the train's span is short by the latter, its sample high
    assert np.mean(round_trip_rests(b)) - np.mean(round_trip_rests(a)) == pytest.approx(
        3.5, abs=0.1
    )
    t0 = a[0]["capture_time"]
    firsts = first_datagram_delays(b, lambda t: t - t0)
    assert np.median(firsts) == pytest.approx(0.5, abs=0.01)
    assert np.median(first_datagram_delays(a, lambda t: t - t0)) == pytest.approx(0, abs=0.01)
    # the first frame (the same configuration and stage times in both) is exactly 2 + 3 ms later
    # (the first datagram's delay shortens its train as much as it delays it)
    assert a[0]["config"] == b[0]["config"]
    assert b[0]["e2e_ms"] - a[0]["e2e_ms"] == pytest.approx(5.0, abs=1e-3)


def _recorded_with_overhead(tmp_path: Path, extra_ms: np.ndarray, gap_ms: float) -> Path:
    """A 4-s simulated run carrying a known overhead, relabelled as a live one."""
    out = tmp_path / "run"
    run_simulation(SimSettings(duration_s=4.0, out=out, seed=3))  # the folder's files
    run = load_run_as_live(out)
    simulate_run(
        run, seed=3, out=out, extra_draws_ms=extra_ms, send_gaps_ms=[gap_ms],
        first_delays_ms=[0.4],
    )  # fmt: skip
    load_run_as_live(out)
    return out


def load_run_as_live(out: Path):
    summary = json.loads((out / "summary.json").read_text())
    summary["level"] = "live"
    (out / "summary.json").write_text(json.dumps(summary))
    return load_run(out)


def test_compare_recovers_an_injected_overhead(tmp_path):
    extra = np.random.default_rng(7).exponential(2.0, 500)  # a tail, not a uniform jitter
    run = _recorded_with_overhead(tmp_path, extra, gap_ms=1.5)
    result = compare_run(run, seeds=1)
    over = result["overhead_ms"]
    assert over["model"] == "empirical"
    assert over["send_gap"]["p50"] == pytest.approx(1.5, abs=1e-3)
    assert over["first_datagram_delay"]["p50"] == pytest.approx(0.4, abs=0.01)
    assert over["added_to_downlink_delay"] == pytest.approx(np.mean(extra), abs=0.5)
    sim = _telemetry(run / "compare" / "seed-3")
    assert np.median(send_gaps(sim)) == pytest.approx(1.5, abs=1e-3)
    live_rest = round_trip_rests(load_run(run).records)
    assert np.mean(round_trip_rests(sim)) == pytest.approx(np.mean(live_rest), abs=0.6)
    uniform = compare_run(run, seeds=1, overhead_model="uniform")
    assert uniform["overhead_ms"]["model"] == "uniform"
    assert uniform["overhead_ms"]["downlink_jitter"] > 0


def test_cli_refuses_an_unknown_overhead_model(tmp_path):
    run = tmp_path / "run"
    run_simulation(SimSettings(duration_s=2.0, out=run, seed=3))
    load_run_as_live(run)
    r = CliRunner().invoke(app, ["compare", str(run), "--overhead-model", "bogus"])
    assert r.exit_code == 2 and "--overhead-model" in r.output and "empirical" in r.output


@pytest.mark.parametrize("engine", ["onnx", "torch-compiled", "torch"])
def test_a_model_engine_run_draws_from_its_measured_stage_times(tmp_path, engine):
    run = tmp_path / "run"
    run_simulation(SimSettings(duration_s=2.0, out=run, seed=3))
    summary = json.loads((run / "summary.json").read_text())
    summary |= {"level": "live", "engine": engine}
    (run / "summary.json").write_text(json.dumps(summary))
    recs = [{**r, "head_ms": 30.0} for r in _telemetry(run)]
    (run / "telemetry.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    sim = simulate_run(load_run(run), seed=3, out=tmp_path / "sim")
    counts: dict[str, int] = {}
    for r in recs:
        counts[r["config"]] = counts.get(r["config"], 0) + 1
    live_configs = {k for k, n in counts.items() if n > 1}  # with one frame: no measured spread
    heads = [r["head_ms"] for r in sim if r["config"] in live_configs and r.get("head_ms")]
    assert heads and all(h == pytest.approx(30.0) for h in heads)
    as_profile = simulate_run(load_run(run), seed=3, out=tmp_path / "p", engine_profile="profile")
    assert all(r["head_ms"] != pytest.approx(30.0) for r in as_profile if r.get("head_ms"))


def test_datagram_accounting_finds_the_hop_that_lost_them(tmp_path):
    run = tmp_path / "run"
    run_simulation(SimSettings(duration_s=2.0, out=run, seed=3))
    summary = json.loads((run / "summary.json").read_text())
    summary |= {"level": "live", "node": {"endpoint": {"sent": 1000, "received": 20}}}
    (run / "summary.json").write_text(json.dumps(summary))
    link = {
        "vehicle_endpoint": {"received": 990},  # 10 lost on the way to the link
        "up": {"forwarded": 985, "model": {"dropped": {"queue": 5}}, "driver_dropped": {}},
        "down": {"forwarded": 20, "model": {"offered": 20}},
    }
    (run / "link.json").write_text(json.dumps(link))
    (run / "cloud.json").write_text(json.dumps({"endpoint": {"received": 980, "sent": 21}}))
    acct = datagram_accounting(load_run(run))
    assert acct["lost_in_host_up"] == 10 + 5  # vehicle -> link, link -> cloud (not the queue's 5)
    assert acct["up"]["link_dropped"] == 5
    assert acct["lost_in_host_down"] == 1 and acct["incomplete_frames"] == 0
    (run / "cloud.json").unlink()
    assert datagram_accounting(load_run(run))["lost_in_host_up"] is None  # not counted: unknown
