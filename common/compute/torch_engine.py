"""The ``torch`` engine: the model pipelines of :mod:`common.perception.pipeline`, measured.

The vehicle engine runs :class:`~common.perception.pipeline.VehiclePipeline` (or
:func:`~common.perception.pipeline.run_onboard`) on the next inputs of its frame source, which it
prepares while the loop is idle; the cloud engine runs
:class:`~common.perception.pipeline.CloudPipeline` with each vehicle's BEV history. The work is
done when they return: ``duration_s`` is what it measured.

Both compute where their model is (``model.to(device)``: the nodes' ``--device``); the stage
timings then come from the device's :class:`~common.perception.device.StageClock`, and
``describe()`` names the device.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

from common.compute.base import CloudResult, LocalResult, OnboardResult
from common.perception.cpm import cpm_spec
from common.perception.pipeline import CloudPipeline, VehiclePipeline, run_onboard


class TorchVehicleEngine:
    """The vehicle part of the model on the frames of ``source``.

    ``model``: the BEVFormer, or a :class:`~common.compute.parts.PartsModel` (the ``onnx`` and
    ``torch-compiled`` engines, ``name`` saying which).

    ``stamp_capture``: synthetic scenes take each frame's capture time (dataset samples keep
    their own). ``history`` is the model's BEV history for onboard runs. ``source`` yields model
    inputs, or dataset frames (with ``inputs`` and ``sample_token``): then :meth:`sample_token`
    tells which sample a frame was (until :meth:`forget`).
    """

    name = "torch"

    def __init__(
        self,
        model: Any,
        source: Iterator[Any],
        *,
        vehicle_id: int,
        hmac_key: bytes | None,
        history: Any,
        stamp_capture: bool = True,
        warmup_seed: int = 10_000,
        clock: Callable[[], float] = time.time,
        name: str = "torch",
        warm_splits: tuple[int, ...] = (),
    ) -> None:
        self.name = name
        self.warm_splits = warm_splits
        self.model = model
        self.source = source
        self.vehicle_id = vehicle_id
        self.history = history
        self.stamp_capture = stamp_capture
        self.warmup_seed = warmup_seed
        self.pipeline = VehiclePipeline(
            model, vehicle_id=vehicle_id, hmac_key=hmac_key, clock=clock
        )
        self._inputs: Any = None
        self._tokens: dict[int, str] = {}

    def sample_token(self, seq: int) -> str | None:
        """The dataset sample frame ``seq`` was made of (None for synthetic frames)."""
        return self._tokens.get(seq)

    def forget(self, seq: int) -> None:
        self._tokens.pop(seq, None)

    def prepare(self) -> bool:
        if self._inputs is not None:
            return False
        self._inputs = next(self.source)
        return True

    def warmup(self) -> None:
        """Run the vehicle part once and load the CPM decoder, so the first cycle is typical; on
        a parts runtime, also build the vehicle part at ``warm_splits`` (export or compile)."""
        if self.warm_splits and hasattr(self.model, "prepare"):
            self.model.prepare(self.warm_splits, ("vehicle",))
        inputs = self.model.example_inputs(seed=self.warmup_seed)
        self.pipeline.process(inputs, 1, "fp32", seq=0, capture_time=1.2e9)
        cpm_spec()

    def _take(self, capture_time: float, seq: int) -> Any:
        inputs = self._inputs if self._inputs is not None else next(self.source)
        self._inputs = None
        if hasattr(inputs, "sample_token"):  # a dataset frame
            if len(self._tokens) > 10_000:  # frames never forgotten (a driver without results)
                self._tokens.clear()
            self._tokens[seq] = inputs.sample_token
            inputs = inputs.inputs
        if self.stamp_capture:
            inputs = replace(inputs, meta=replace(inputs.meta, timestamp=capture_time))
        return inputs

    def encode(
        self, *, seq: int, split: int, precision: str, capture_time: float, send_time: float
    ) -> LocalResult:
        inputs = self._take(capture_time, seq)
        t0 = time.perf_counter()
        out = self.pipeline.process(inputs, split, precision, seq=seq, capture_time=capture_time)
        return LocalResult(out.frame.data, out.timings, time.perf_counter() - t0)

    def onboard(self, *, seq: int, precision: str | None, capture_time: float) -> OnboardResult:
        inputs = self._take(capture_time, seq)
        t0 = time.perf_counter()
        out = run_onboard(
            self.model, inputs, station_id=self.vehicle_id, capture_time=capture_time,
            history=self.history,
        )  # fmt: skip
        return OnboardResult(
            tuple(out.cpm), len(out.detections), out.timings, time.perf_counter() - t0
        )

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": self.model.config.name,
            "device": _device(self.model),
            **_runtime(self.model),
        }

    def close(self) -> None:
        self.pipeline.close()


class TorchCloudEngine:
    """The cloud part of the model; one BEV history per vehicle (``new_history()`` makes one).
    ``warmup_frame()`` makes the frame :meth:`warmup` runs (signed as the decoder expects)."""

    name = "torch"

    def __init__(
        self,
        pipeline: CloudPipeline,
        new_history: Callable[[], Any],
        *,
        warmup_frame: Callable[[], bytes] | None = None,
        name: str = "torch",
        warm_splits: tuple[int, ...] = (),
    ) -> None:
        self.name = name
        self.warm_splits = warm_splits
        self.pipeline = pipeline
        self.new_history = new_history
        self.warmup_frame = warmup_frame
        self.histories: dict[int, Any] = {}

    def warmup(self) -> None:
        """One frame through the cloud part and the CPM encoder (lazy initialisation); on a
        parts runtime, also build the cloud part at ``warm_splits``."""
        model = self.pipeline.model
        if self.warm_splits and hasattr(model, "prepare"):
            model.prepare(self.warm_splits, ("cloud",))
        if self.warmup_frame is not None:
            self.pipeline.process(self.warmup_frame(), history=self.new_history())

    def process(self, data: bytes, vehicle_id: int) -> CloudResult:
        history = self.histories.get(vehicle_id)
        if history is None:
            history = self.histories[vehicle_id] = self.new_history()
        t0 = time.perf_counter()
        done = self.pipeline.process(data, history=history)
        h = done.header
        return CloudResult(
            h.vehicle_id, h.seq, tuple(done.cpm), len(done.detections), dict(done.timings),
            time.perf_counter() - t0,
        )  # fmt: skip

    def forget(self, vehicle_id: int) -> None:
        self.histories.pop(vehicle_id, None)

    def describe(self) -> dict[str, Any]:
        model = self.pipeline.model
        return {
            "name": self.name,
            "model": model.config.name,
            "device": _device(model),
            **_runtime(model),
        }

    def close(self) -> None:
        self.pipeline.close()


def _device(model: Any) -> str:
    return str(getattr(model, "device", "cpu"))


def _runtime(model: Any) -> dict[str, Any]:
    runtime = getattr(model, "runtime", None)
    return runtime.describe() if runtime is not None else {}
