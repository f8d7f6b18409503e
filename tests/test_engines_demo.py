"""The demo's engine choice: the fastest engines available, torch with one line without onnxruntime."""

from __future__ import annotations

import importlib.util

from bevsplit import demo
from common.compute import base


def test_auto_runs_onnx_on_the_vehicle_when_onnxruntime_is_there(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(base.importlib.util, "find_spec", lambda name: real("json"))
    said: list[str] = []
    assert demo.node_engines("auto", said.append) == ("onnx", base.FASTEST_CLOUD_ENGINE)
    assert said == []


def test_auto_falls_back_to_torch_with_one_line(monkeypatch):
    monkeypatch.setattr(base.importlib.util, "find_spec", lambda name: None)
    said: list[str] = []
    assert demo.node_engines("auto", said.append) == ("torch", base.FASTEST_CLOUD_ENGINE)
    assert len(said) == 1 and "onnxruntime is not installed" in said[0]


def test_a_named_engine_runs_on_both_nodes():
    assert demo.node_engines("torch-compiled", print) == ("torch-compiled", "torch-compiled")
    assert demo.DemoSettings().engine == "auto" and "auto" in demo.ENGINES
