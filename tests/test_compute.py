"""The compute engines (common.compute): the emulated engine's draws, frames and replies follow
its profile; the torch engine is today's pipeline. All seeded and offline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.adaptation.keys import ConfigKey
from common.adaptation.profile import Component, load_profile
from common.codec.frame import FrameDecodeError, FrameDecoder
from common.compute.emulated import (
    DEFAULT_CPM_OBJECTS,
    DEFAULT_CV,
    SIZE_SLACK_BYTES,
    EmulatedCloudEngine,
    EmulatedVehicleEngine,
    StageSampler,
    downlink_bytes,
    emulated_limits,
    frame_wire_bytes,
    tensor_name,
)
from common.compute.torch_engine import TorchCloudEngine, TorchVehicleEngine
from common.perception.cpm import decode_cpm
from common.perception.model import BEVHistory, build_model
from common.perception.pipeline import CloudPipeline, VehiclePipeline, allowed_shapes, run_onboard
from common.wire.fragments import HEADER_BYTES

KEY = bytes(range(32))
VID = 7
SEQ = 1_797_437_523_333_577  # a live node's seq: its start time in microseconds
T = 1_797_437_523.5


def paper():
    return load_profile("paper")


def vehicle(profile, seed=0, key=KEY):
    return EmulatedVehicleEngine(profile, vehicle_id=VID, hmac_key=key, seed=seed)


def cloud(profile, seed=0, keys=None):
    keys = {VID: KEY} if keys is None else keys
    limits = emulated_limits(profile, authenticated=bool(keys))
    return EmulatedCloudEngine(profile, FrameDecoder(limits, hmac_keys=keys or None), seed=seed)


def encode(engine, key: ConfigKey, seq=SEQ):
    return engine.encode(
        seq=seq, split=key.split, precision=str(key.precision), capture_time=T, send_time=T
    )


# -------------------------------------------------------------------------------- stage times


def test_draws_have_the_components_mean_and_spread():
    sampler = StageSampler(np.random.default_rng(1))
    c = Component(name="head", stage="cloud", mean_ms=20.8, std_ms=1.35)
    x = np.array([sampler.draw(c) for _ in range(20_000)])
    assert x.mean() == pytest.approx(20.8, rel=0.005)
    assert x.std() == pytest.approx(1.35, rel=0.03)
    assert x.min() > 0


def test_a_component_without_spread_gets_the_stated_coefficient_of_variation():
    sampler = StageSampler(np.random.default_rng(2))
    c = Component(name="inference", stage="local", mean_ms=486.0)
    x = np.array([sampler.draw(c) for _ in range(20_000)])
    assert x.mean() == pytest.approx(486.0, rel=0.005)
    assert x.std() == pytest.approx(DEFAULT_CV * 486.0, rel=0.03)
    # Mean 0 takes no time; spread 0 is exactly the mean.
    assert sampler.draw(Component(name="c2v", stage="downlink", mean_ms=0.0)) == 0.0
    assert sampler.draw(Component(name="x", stage="local", mean_ms=3.0, std_ms=0.0)) == 3.0


def test_engine_durations_follow_the_profile_per_configuration_and_are_seeded():
    p = paper()
    key = ConfigKey(3, "fp16")
    c = next(x for x in p.configs if x.key == key)
    v = vehicle(p, seed=5)
    runs = [encode(v, key, SEQ + i) for i in range(3000)]
    local = np.array([r.duration_s * 1e3 for r in runs])
    assert local.mean() == pytest.approx(c.local_ms, rel=0.01)
    assert local.std() == pytest.approx(c.stage("local").std_ms, rel=0.06)
    assert set(runs[0].timings) == {"backbone", "compression"}
    assert math.fsum(runs[0].timings.values()) / 1e3 == pytest.approx(runs[0].duration_s)
    again = vehicle(p, seed=5)
    assert [encode(again, key, SEQ + i).timings for i in range(5)] == [r.timings for r in runs[:5]]
    other = vehicle(p, seed=6)
    assert encode(other, key).timings != runs[0].timings

    cl = cloud(p, seed=9)
    frame = runs[0].frame
    head = np.array([cl.process(frame, VID).duration_s * 1e3 for _ in range(2000)])
    assert head.mean() == pytest.approx(c.cloud_ms, rel=0.01)
    assert head.std() == pytest.approx(c.stage("cloud").std_ms, rel=0.06)


def test_describe_states_the_spread_assumed():
    d = vehicle(paper()).describe()
    assert d["name"] == "emulated" and d["profile"] == "paper"
    assert d["default_cv"] == DEFAULT_CV
    assert "onboard,fp32:inference" in d["default_cv_applies_to"]


# ------------------------------------------------------------------------------------- frames


@pytest.mark.parametrize("name", ["paper", "nano-cpu"])
def test_frames_have_the_profile_payload_on_the_wire_and_decode(name):
    p = load_profile(name)
    v, cl = vehicle(p), cloud(p)
    for c in p.active():
        if c.mode != "hybrid":
            continue
        r = encode(v, c.key)
        want = c.payload_bits / 8
        got = frame_wire_bytes(p, len(r.frame))
        # Within SIZE_SLACK_BYTES of the profile's payload: the sizes a frame has step by an
        # element, by a fragment header where a byte more needs another datagram, and by an
        # entry of the chunk table where an element more starts another chunk.
        assert abs(got - want) <= SIZE_SLACK_BYTES, (c.key, got, want)
        assert SIZE_SLACK_BYTES >= HEADER_BYTES
        done = cl.process(r.frame, VID)
        assert (done.vehicle_id, done.seq) == (VID, SEQ)
        decoded = cl.decoder.decode(r.frame)
        assert decoded.header.split == c.split and decoded.header.precision == c.precision
        assert list(decoded.tensors) == [tensor_name(c.precision)]


def test_emulated_frames_meet_the_decoders_checks():
    p = paper()
    r = encode(vehicle(p), ConfigKey(2, "fp8"))
    bad = bytearray(r.frame)
    bad[len(bad) // 2] ^= 0x01
    with pytest.raises(FrameDecodeError):
        cloud(p).process(bytes(bad), VID)  # the HMAC no longer matches
    with pytest.raises(FrameDecodeError):
        cloud(p, keys={VID: bytes(32)}).process(r.frame, VID)  # another key
    unsigned = encode(vehicle(p, key=None), ConfigKey(2, "fp8"))
    with pytest.raises(FrameDecodeError):
        cloud(p).process(unsigned.frame, VID)  # keys: CRC-only frames are refused
    assert cloud(p, keys={}).process(unsigned.frame, VID).seq == SEQ
    # A frame sized for another profile has a shape this cloud does not allow.
    nano = encode(vehicle(load_profile("nano-cpu")), ConfigKey(4, "fp8"))
    with pytest.raises(FrameDecodeError) as err:
        cloud(p).process(nano.frame, VID)
    assert err.value.reason == "shape"


# --------------------------------------------------------------------------------------- CPMs


def test_cloud_replies_carry_a_cpm_of_the_downlink_size():
    p = load_profile("nano-cpu")
    c = next(x for x in p.active() if x.key == ConfigKey(4, "fp16"))
    done = cloud(p).process(encode(vehicle(p), c.key).frame, VID)
    size = sum(map(len, done.cpm))
    target = downlink_bytes(c)
    assert target is not None and target * 0.99 <= size <= target
    decoded = [decode_cpm(seg) for seg in done.cpm]
    assert sum(len(d.objects) for d in decoded) == done.objects > 255  # segmented
    assert decoded[0].station.station_id == VID


def test_without_a_downlink_size_the_cpm_has_the_stated_objects():
    p = paper()
    done = cloud(p).process(encode(vehicle(p), ConfigKey(1, "fp32")).frame, VID)
    assert done.objects == DEFAULT_CPM_OBJECTS
    assert sum(len(decode_cpm(s).objects) for s in done.cpm) == DEFAULT_CPM_OBJECTS


def test_onboard_draws_the_onboard_row_and_answers_a_cpm():
    p = paper()
    v = vehicle(p)
    out = v.onboard(seq=SEQ, precision="fp16", capture_time=T)
    assert set(out.timings) == {"inference", "cpm"}
    assert len(decode_cpm(out.cpm[0]).objects) == out.objects == DEFAULT_CPM_OBJECTS
    fallback = v.onboard(seq=SEQ, precision=None, capture_time=T)  # the first row: fp32
    assert fallback.timings["inference"] == pytest.approx(486.0, rel=0.6)
    with pytest.raises(ValueError, match="no onboard"):
        vehicle(load_profile("nano-cpu")).onboard(seq=SEQ, precision=None, capture_time=T)


# -------------------------------------------------------------------------------------- torch


@pytest.fixture(scope="module")
def test_model():
    return build_model("test")


def test_torch_engine_is_the_pipeline(test_model):
    model = test_model
    clock = lambda: T  # noqa: E731
    inputs = model.example_inputs(seed=4)
    frames = iter([inputs, inputs])
    engine = TorchVehicleEngine(
        model, frames, vehicle_id=VID, hmac_key=KEY, history=BEVHistory(), stamp_capture=False,
        clock=clock,
    )  # fmt: skip
    assert engine.prepare() and not engine.prepare()  # the next inputs, once
    got = engine.encode(seq=SEQ, split=3, precision="fp16", capture_time=T, send_time=T)
    ref = VehiclePipeline(model, vehicle_id=VID, hmac_key=KEY, clock=clock)
    want = ref.process(inputs, 3, "fp16", seq=SEQ, capture_time=T)
    ref.close()
    assert got.frame == want.frame.data
    assert set(got.timings) == set(want.timings) and got.duration_s > 0

    decoder = FrameDecoder(allowed_shapes(model), hmac_keys={VID: KEY})
    cl = TorchCloudEngine(CloudPipeline(model, decoder), BEVHistory)
    done = cl.process(got.frame, VID)
    ref_cloud = CloudPipeline(model, FrameDecoder(allowed_shapes(model), hmac_keys={VID: KEY}))
    want_cloud = ref_cloud.process(got.frame, history=BEVHistory())
    assert done.cpm == tuple(want_cloud.cpm) and done.objects == len(want_cloud.detections)
    assert (done.vehicle_id, done.seq) == (VID, SEQ)
    assert VID in cl.histories
    cl.forget(VID)
    assert VID not in cl.histories

    onboard = engine.onboard(seq=SEQ + 1, precision=None, capture_time=T)
    want_onboard = run_onboard(model, inputs, station_id=VID, capture_time=T, history=BEVHistory())
    assert onboard.cpm == tuple(want_onboard.cpm)
    engine.close()
    cl.close()
    ref_cloud.close()


def test_an_emulated_static_configuration_must_be_the_profiles():
    from vehicle.checks import check_static_in_profile
    from vehicle.settings import VehicleSettings

    ok = VehicleSettings(insecure=True, engine="emulated", mode="static", split=5, precision="fp8")
    check_static_in_profile(ok, paper())
    bad = VehicleSettings(
        insecure=True, engine="emulated", mode="static", split=9, precision="fp16"
    )
    with pytest.raises(ValueError, match="--split 9 --precision fp16: not a configuration"):
        check_static_in_profile(bad, paper())
    check_static_in_profile(
        VehicleSettings(insecure=True, engine="emulated"), paper()
    )  # adaptive: any


def test_demo_refuses_an_unknown_engine():
    from typer.testing import CliRunner

    from bevsplit.cli import app

    result = CliRunner().invoke(app, ["demo", "--engine", "tensorflow", "--duration", "1"])
    assert result.exit_code == 2
    assert (
        "--engine 'tensorflow': expected one of auto, torch, onnx, torch-compiled, emulated"
        in result.stderr
    )


def test_limits_from_a_vehicles_sizes_are_the_limits_sized_afresh():
    p = paper()
    v = vehicle(p)
    assert emulated_limits(p, authenticated=True, sizer=v.frames) == emulated_limits(
        p, authenticated=True
    )
    with pytest.raises(ValueError):
        emulated_limits(p, authenticated=False, sizer=v.frames)  # a signing engine's sizes


def test_engines_sharing_sizes_make_the_same_frames_and_cpms():
    p = paper()
    first = EmulatedVehicleEngine(p, vehicle_id=3, hmac_key=KEY, seed=0)
    first.warmup()
    alone = EmulatedVehicleEngine(p, vehicle_id=VID, hmac_key=KEY, seed=0)
    alone.warmup()
    shared = EmulatedVehicleEngine(p, vehicle_id=VID, hmac_key=KEY, seed=0, sizes_from=first)
    shared.warmup()
    assert shared.cpms.shared and not alone.cpms.shared
    for key in (ConfigKey(2, "fp8"), ConfigKey(4, "fp16")):
        assert encode(shared, key).frame == encode(alone, key).frame
    for q in ("fp32", None):
        a = alone.onboard(seq=SEQ, precision=q, capture_time=T)
        b = shared.onboard(seq=SEQ, precision=q, capture_time=T)
        assert a.cpm == b.cpm and a.objects == b.objects
