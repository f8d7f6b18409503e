"""The demo's engine choice: the fastest engines available, torch-compiled with one line without
onnxruntime; the shipped profile measured with them."""

from __future__ import annotations

import importlib.util

from bevsplit import demo
from common.compute import base
from common.compute.shipped_profiles import SHIPPED_PROFILES


def test_auto_runs_onnx_on_both_when_onnxruntime_is_there(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(base.importlib.util, "find_spec", lambda name: real("json"))
    said: list[str] = []
    assert demo.node_engines("auto", said.append) == ("onnx", "onnx") == base.FASTEST_ENGINES
    assert said == []


def test_auto_falls_back_to_torch_compiled_with_one_line(monkeypatch):
    monkeypatch.setattr(base.importlib.util, "find_spec", lambda name: None)
    said: list[str] = []
    assert demo.node_engines("auto", said.append) == ("torch-compiled", "torch-compiled")
    assert len(said) == 1 and "onnxruntime is not installed" in said[0]


def test_a_named_engine_runs_on_both_nodes():
    assert demo.node_engines("torch-compiled", print) == ("torch-compiled", "torch-compiled")
    assert demo.DemoSettings().engine == "auto" and "auto" in demo.ENGINES


def test_without_a_profile_the_demo_takes_the_one_measured_with_its_engines():
    from common.adaptation.profile import load_profile

    auto = demo.default_profile("nano", *base.FASTEST_ENGINES)
    assert auto == "nano-cpu-onnx"
    assert demo.default_profile("nano", "torch", "torch") == "nano-cpu"
    assert demo.default_profile("tiny", "onnx", "onnx") == demo.DEFAULT_DEMO_PROFILE
    for (model, *_), name in SHIPPED_PROFILES.items():  # every one is shipped, for its model
        assert load_profile(name).source.model.startswith(model)
    vehicle, cloud = base.FASTEST_ENGINES
    notes = load_profile(auto).notes  # measured with them
    assert any(n.startswith(f"engines: vehicle {vehicle}, cloud {cloud};") for n in notes)


def test_the_demo_runs_the_trained_micro_model_on_its_measured_profile(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(base.importlib.util, "find_spec", lambda name: real("json"))
    s = demo.demo_settings()
    assert (s.model, s.checkpoint, s.profile) == ("micro", "micro-world", "micro-world-cpu-onnx")
    loop = demo.loop_defaults(s.profile)
    assert (s.period_ms, s.lat_max_ms, s.accuracy_tolerance) == (
        loop["period_ms"],
        loop["lat_max_ms"],
        loop["accuracy_tolerance"],
    )
    assert s.trace_scale == demo.default_trace_scale(s.profile) == 1.4
    assert demo.checkpoint_args(s, "onnx") == ["--checkpoint", "micro-world"]
    assert demo.checkpoint_args(s, "emulated") == []  # no model to load
    assert demo.demo_settings(checkpoint="random").checkpoint is None
    nano = demo.demo_settings(model="nano")  # no shipped checkpoint: random weights, its loop
    assert nano.checkpoint is None and nano.profile == "nano-cpu-onnx" and nano.period_ms == 2000
    torch = demo.demo_settings(engine="torch")  # the profile measured on torch, the same loop
    assert torch.profile == "micro-world-cpu" and torch.period_ms == s.period_ms


def test_the_link_shaper_runs_real_time_beside_computing_nodes():
    """auto: a model engine's vehicle and cloud keep the default priority (they compute flat
    out); the link shaper, which relays and waits, runs real-time so that their load does not
    delay its datagrams; the emulated engine's nodes all run real-time; a given priority is every
    node's."""
    s = demo.demo_settings()
    assert s.engine != "emulated"
    got = {n: demo.node_priority(s, n) for n in ("vehicle", "cloud", "link")}
    assert got == {"vehicle": "normal", "cloud": "normal", "link": "realtime"}
    emulated = demo.demo_settings(engine="emulated")
    assert {demo.node_priority(emulated, n) for n in ("vehicle", "cloud", "link")} == {"realtime"}
    nice = demo.demo_settings(priority="nice")
    assert {demo.node_priority(nice, n) for n in ("vehicle", "cloud", "link")} == {"nice"}


def test_the_vehicle_node_defaults_to_its_models_measured_profile():
    """Without --profile the vehicle node decides on the trade-offs measured for its model and
    engine (the demo's table), not on another model's."""
    from common.compute.shipped_profiles import default_profile
    from vehicle.sources import resolve_profile

    said: list[str] = []
    assert resolve_profile(None, said.append, "micro", "onnx").name == "micro-world-cpu-onnx"
    assert resolve_profile(None, said.append, "micro", "torch").name == default_profile(
        "micro", "torch", "torch"
    )
    assert resolve_profile(None, said.append, "nano", "torch").name == "nano-cpu"
    assert resolve_profile(None, said.append, "micro", "emulated").name == "micro-world-cpu-onnx"
    assert resolve_profile(None, said.append, "nano", "emulated").name == "nano-cpu"
    assert resolve_profile("paper", said.append, "micro", "onnx").name == "paper"
    assert not said
