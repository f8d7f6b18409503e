"""``--device cpu|cuda|cuda:N``: spelling and availability checks, the one-line refusals of every
command that takes a device, the precision policy per device, the synchronised stage clock
(with a fake synchronisation and a fake wall clock), torch's device memory figures (with a fake
``torch.cuda``), and that the model creates every tensor on its own device.

The CUDA tests at the end run only where torch sees a GPU (they skip on a CPU build).
"""

from __future__ import annotations

import ast
import dataclasses
import traceback
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError
from torch.overrides import TorchFunctionMode
from typer.testing import CliRunner

from bevsplit.cli import app
from cloud.settings import CloudSettings
from common.compute.torch_engine import TorchCloudEngine, TorchVehicleEngine
from common.datasets.fidelity import box_agreement
from common.perception.device import (
    DeviceError,
    StageClock,
    parse_device,
    resolve_device,
    stage_clock,
)
from common.perception.model import BEVHistory, build_model
from common.perception.model.features import policy
from common.perception.pipeline import CloudPipeline, VehiclePipeline
from common.profiling.memory import peak_device_mb, reset_peak_device
from common.profiling.profiler import Frame, Profiler, ProfilerError, ProfileSettings
from vehicle.settings import VehicleSettings

ROOT = Path(__file__).resolve().parent.parent
MODEL_DIR = ROOT / "common" / "perception" / "model"
HAS_CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device for this torch build")
no_cuda = pytest.mark.skipif(HAS_CUDA, reason="this machine has a CUDA device")
runner = CliRunner()


@pytest.fixture(scope="module")
def model():
    return build_model("test")


class FakeCuda:
    """Stands in for ``torch.cuda``: a number of devices, and the memory calls recorded."""

    def __init__(self, count: int = 1, allocated: int = 0) -> None:
        self.count = count
        self.allocated = allocated
        self.calls: list[tuple[str, object]] = []

    def is_available(self) -> bool:
        return self.count > 0

    def device_count(self) -> int:
        return self.count

    def reset_peak_memory_stats(self, device) -> None:
        self.calls.append(("reset", device))

    def max_memory_allocated(self, device) -> int:
        self.calls.append(("peak", device))
        return self.allocated


class FakeClock:
    """A wall clock that advances ``step`` seconds per read, and a synchronisation that records
    how many reads it preceded."""

    def __init__(self, step: float = 0.25) -> None:
        self.t = 0.0
        self.step = step
        self.reads = 0
        self.syncs = 0
        self.unsynced_reads = 0

    def synchronize(self) -> None:
        self.syncs += 1

    def perf_counter(self) -> float:
        if self.syncs != self.reads + 1:
            self.unsynced_reads += 1
        self.reads += 1
        self.t += self.step
        return self.t

    def stage_clock(self) -> StageClock:
        return StageClock(self.synchronize, self.perf_counter)


# --------------------------------------------------------------------------- names and checks


@pytest.mark.parametrize(
    ("text", "name"),
    [("cpu", "cpu"), ("cuda", "cuda"), ("cuda:0", "cuda:0"), (" CUDA:12 ", "cuda:12")],
)
def test_device_names_are_read_canonically(text, name):
    assert parse_device(text) == name


@pytest.mark.parametrize("text", ["gpu", "cuda:", "cuda:x", "cpu:0", "cuda:1234", "", "mps"])
def test_misspelt_devices_are_refused_naming_the_option(text):
    with pytest.raises(DeviceError) as exc:
        parse_device(text, "--cloud-device")
    assert str(exc.value).startswith("--cloud-device: expected cpu, cuda or cuda:N")
    assert "\n" not in str(exc.value)


def test_a_long_bad_device_is_quoted_bounded():
    with pytest.raises(DeviceError) as exc:
        parse_device("x" * 10_000)
    assert len(str(exc.value)) < 200


def test_resolve_cpu_and_a_fake_gpu():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("cuda", cuda=FakeCuda(1)) == torch.device("cuda", 0)
    assert resolve_device("cuda:1", cuda=FakeCuda(2)) == torch.device("cuda", 1)


def test_resolve_a_gpu_index_beyond_the_machine():
    with pytest.raises(DeviceError, match=r"^--device cuda:2: this machine has 2 CUDA device"):
        resolve_device("cuda:2", cuda=FakeCuda(2))


def test_resolve_cuda_without_a_gpu_says_so_in_one_line():
    with pytest.raises(DeviceError) as exc:
        resolve_device("cuda", "--vehicle-device", cuda=FakeCuda(0))
    msg = str(exc.value)
    assert msg.startswith("--vehicle-device cuda: no CUDA device is available")
    assert torch.__version__ in msg and "\n" not in msg


# ------------------------------------------------------------------------------- the commands


def test_settings_take_a_device_and_refuse_a_misspelt_one():
    assert (
        VehicleSettings(insecure=True, cloud="udp://127.0.0.1:9", device="cuda:1").device
        == "cuda:1"
    )
    assert CloudSettings(insecure=True, device="CUDA").device == "cuda"
    assert VehicleSettings(insecure=True, cloud="udp://127.0.0.1:9").device == "cpu"
    with pytest.raises(ValidationError, match="expected cpu, cuda or cuda:N"):
        CloudSettings(insecure=True, device="gpu")


def _one_line_error(result, starts: str) -> None:
    lines = [ln for ln in result.output.splitlines() if ln.strip() and "WARNING" not in ln]
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith(starts), result.output


@no_cuda
def test_cloud_serve_with_cuda_on_a_cpu_build_is_one_line(tmp_path):
    res = runner.invoke(
        app, ["cloud", "serve", "--insecure", "--model", "test", "--device", "cuda:0"]
    )
    _one_line_error(res, "cloud: --device cuda:0: no CUDA device is available")


@no_cuda
def test_vehicle_run_with_cuda_on_a_cpu_build_is_one_line(tmp_path):
    args = ["vehicle", "run", "--insecure", "--cloud", "udp://127.0.0.1:9", "--model", "test", "--mode",
            "static", "--split", "1", "--estimator", "last", "--device", "cuda",
            "--out", str(tmp_path / "v"), "--profile", "paper"]  # fmt: skip
    _one_line_error(runner.invoke(app, args), "vehicle: --device cuda: no CUDA device")


def test_vehicle_run_with_a_misspelt_device_is_one_line(tmp_path):
    args = ["vehicle", "run", "--insecure", "--cloud", "udp://127.0.0.1:9", "--device", "gpu0"]
    _one_line_error(runner.invoke(app, args), "vehicle: --device: expected cpu, cuda or cuda:N")


@no_cuda
@pytest.mark.parametrize("option", ["--vehicle-device", "--cloud-device"])
def test_demo_refuses_cuda_on_a_cpu_build_before_starting(option, tmp_path):
    res = runner.invoke(app, ["demo", option, "cuda", "--out", str(tmp_path / "d")])
    _one_line_error(res, f"error: {option} cuda: no CUDA device is available")
    assert not (tmp_path / "d").exists()  # nothing started, nothing written


def test_demo_refuses_a_misspelt_device_with_the_emulated_engine_too(tmp_path):
    args = ["demo", "--engine", "emulated", "--cloud-device", "tpu", "--out", str(tmp_path / "d")]
    _one_line_error(runner.invoke(app, args), "error: --cloud-device: expected cpu, cuda")


@no_cuda
def test_profile_with_cuda_on_a_cpu_build_is_one_line(tmp_path):
    res = runner.invoke(app, ["profile", "--model", "test", "--device", "cuda",
                              "--out", str(tmp_path / "p.json")])  # fmt: skip
    _one_line_error(res, "error: --device cuda: no CUDA device is available")
    assert not (tmp_path / "p.json").exists()


def test_profile_settings_refuse_a_misspelt_device():
    with pytest.raises(ProfilerError, match=r"^--device: expected cpu, cuda or cuda:N"):
        ProfileSettings(device="cuda0")
    assert ProfileSettings(device="cuda:3").device == "cuda:3"  # existence is checked at run


# ----------------------------------------------------------------------- precision per device


def test_precisions_compute_as_before_on_the_cpu():
    for device in (None, "cpu", torch.device("cpu")):
        assert policy("fp32", device).compute == torch.float32
        assert policy("fp16", device).compute == torch.float16
        assert policy("fp8", device).compute == torch.bfloat16
        assert policy("fp8", device).output == torch.float8_e4m3fn


def test_fp8_on_a_gpu_computes_in_float16_unless_float8_runs_there():
    from common.perception.model.features import fp8_computes_natively

    p = policy("fp8", "cuda:0")
    native = fp8_computes_natively("cuda:0")
    assert p.compute == (torch.float8_e4m3fn if native else torch.float16)
    assert p.output == torch.float8_e4m3fn  # sent as e4m3 with its scale either way
    assert policy("fp16", "cuda:0").compute == torch.float16
    assert policy("fp32", "cuda:0").compute == torch.float32
    if not HAS_CUDA:
        assert not native


# ------------------------------------------------------------------------------- stage clocks


def test_the_stage_clock_synchronises_before_every_read():
    fake = FakeClock()
    clock = fake.stage_clock()
    assert clock.synchronized
    assert [clock.now() for _ in range(3)] == [0.25, 0.5, 0.75]
    assert fake.syncs == 3 and fake.unsynced_reads == 0


def test_the_cpu_clock_does_not_synchronise():
    assert not stage_clock("cpu").synchronized
    assert not stage_clock(None).synchronized
    assert not stage_clock(torch.device("cpu")).synchronized
    assert stage_clock(torch.device("cuda", 0)).synchronized  # built, never read here


def test_pipelines_time_each_stage_between_synchronised_reads(model):
    fake = FakeClock(step=0.25)
    vp = VehiclePipeline(model, vehicle_id=1, stage_clock=fake.stage_clock())
    cp = CloudPipeline(model, stage_clock=fake.stage_clock())
    try:
        out = vp.process(model.example_inputs(seed=3), 2, "fp16", seq=1, capture_time=1.2e9)
        res = cp.process(out.frame.data, history=BEVHistory())
    finally:
        vp.close()
        cp.close()
    assert out.timings["backbone"] == pytest.approx(250.0)
    assert res.timings == pytest.approx({"decompression": 250.0, "head": 250.0, "cpm": 250.0})
    assert fake.reads == 2 + 4 and fake.unsynced_reads == 0


def test_the_profiler_times_with_the_clock_it_is_given(model):
    fake = FakeClock(step=0.5)
    settings = ProfileSettings(model="test", splits=(1,), frames=2, warmup=1)
    frames = [Frame(model.example_inputs(seed=i)) for i in range(3)]
    profiler = Profiler(settings, model, frames, stage_clock=fake.stage_clock())
    try:
        m = profiler.measure(1, "fp32")
    finally:
        profiler.close()
    for name in ("backbone", "decompression", "head", "cpm"):
        assert m.ms[name] == [500.0, 500.0], name
    assert fake.unsynced_reads == 0
    assert m.peak_vehicle_device_mb is None and m.peak_cloud_device_mb is None  # on the CPU


# --------------------------------------------------------------------------- device memory


def test_device_memory_is_read_from_torch_cuda_on_a_gpu():
    fake = FakeCuda(1, allocated=3 * 2**20)
    dev = torch.device("cuda", 0)
    assert reset_peak_device(dev, cuda=fake)
    assert peak_device_mb(dev, cuda=fake) == pytest.approx(3.0)
    assert fake.calls == [("reset", dev), ("peak", dev)]


def test_device_memory_is_none_on_the_cpu():
    fake = FakeCuda(1, allocated=5)
    assert not reset_peak_device(torch.device("cpu"), cuda=fake)
    assert peak_device_mb("cpu", cuda=fake) is None
    assert peak_device_mb(None, cuda=fake) is None
    assert fake.calls == []


# ------------------------------------------------------------------ tensors on the model's device

FACTORIES = {
    torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.linspace,
    torch.logspace, torch.eye, torch.tensor, torch.rand, torch.randn, torch.randint,
    torch.randperm, torch.scalar_tensor, torch.as_tensor,
}  # fmt: skip


class FactoryRecorder(TorchFunctionMode):
    """Records every tensor factory called without ``device=`` (it would make a CPU tensor
    whatever the model's device), with the model line that called it."""

    def __init__(self) -> None:
        super().__init__()
        self.undevised: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None:
            here = [f for f in traceback.extract_stack() if "/perception/model/" in f.filename]
            where = f"{Path(here[-1].filename).name}:{here[-1].lineno}" if here else "?"
            self.undevised.append(f"torch.{func.__name__} at {where}")
        return func(*args, **kwargs)


def test_every_tensor_the_model_creates_names_a_device(model):
    first = model.example_inputs(seed=1)
    second = model.example_inputs(seed=2)
    second = dataclasses.replace(
        second,
        meta=dataclasses.replace(
            second.meta, scene_token=first.meta.scene_token, timestamp=first.meta.timestamp + 0.5
        ),
    )
    hist = BEVHistory()
    with FactoryRecorder() as rec:
        model(first, history=hist)
        prev, _ = hist.prior(second.meta, (model.config.bev_h * model.config.bev_w, 32))
        assert prev is not None  # the second frame runs the temporal path (shift and rotation)
        for precision in ("fp32", "fp16", "fp8"):
            feats = model.run_local(second, 5, precision)
            model.run_cloud(feats, second.meta, 5, history=BEVHistory())
        model.run_cloud(model.run_local(second, 5, "fp32"), second.meta, 5, history=hist)
    assert hist.resets == 0
    assert rec.undevised == []


# The model's modules on the forward path: tensors made from numpy go to the model's device, and
# nothing there copies to the host but the coder (its detections are numpy arrays).
FORWARD_MODULES = ("attention", "bevformer", "coder", "dcn", "decoder", "encoder", "features",
                   "fpn", "head", "history", "resnet")  # fmt: skip
HOST_ALLOWED = {("coder", "cpu"), ("coder", "numpy")}
NUMPY_ALLOWED = {("bevformer", "example_inputs")}  # synthetic inputs are host images


DTYPES = {"float32", "float64", "float16", "bfloat16", "float8_e4m3fn", "int64", "uint8"}


def _parents(tree: ast.AST) -> dict[ast.AST, ast.AST]:
    return {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}


def _function(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> str | None:
    up = parents.get(node)
    while up is not None:
        if isinstance(up, (ast.FunctionDef, ast.AsyncFunctionDef)):
            return up.name
        up = parents.get(up)
    return None


def _moved_to_a_device(call: ast.Call, parents: dict[ast.AST, ast.AST]) -> bool:
    """Whether ``call`` is the receiver of ``.to(<device>, ...)`` or ``.to(device=...)`` (a
    first argument that is not a ``torch.<dtype>``)."""
    attr, to_call = parents.get(call), parents.get(parents.get(call))
    if not (isinstance(attr, ast.Attribute) and attr.attr == "to"):
        return False
    if not (isinstance(to_call, ast.Call) and to_call.func is attr):
        return False
    if any(k.arg == "device" for k in to_call.keywords):
        return True
    if not to_call.args:
        return False
    first = to_call.args[0]
    return not (isinstance(first, ast.Attribute) and first.attr in DTYPES)


def test_the_forward_path_keeps_tensors_on_the_model_device_by_construction():
    problems = []
    for name in FORWARD_MODULES:
        path = MODEL_DIR / f"{name}.py"
        if not path.is_file():
            continue
        tree = ast.parse(path.read_text())
        parents = _parents(tree)
        for call in (n for n in ast.walk(tree) if isinstance(n, ast.Call)):
            f = call.func
            if not isinstance(f, ast.Attribute):
                continue
            at = f"{name}.py:{call.lineno}"
            if f.attr in ("cpu", "numpy") and (name, f.attr) not in HOST_ALLOWED:
                problems.append(f"{at}: .{f.attr}() on the forward path")
            is_from_numpy = (
                f.attr == "from_numpy" and isinstance(f.value, ast.Name) and f.value.id == "torch"
            )
            if (
                is_from_numpy
                and (name, _function(call, parents)) not in NUMPY_ALLOWED
                and not _moved_to_a_device(call, parents)
            ):
                problems.append(f"{at}: torch.from_numpy(...) not moved to the model's device")
    assert problems == []


def test_the_device_rule_catches_what_it_should():
    """The source check above on a snippet: a host tensor kept, and one moved by dtype only."""
    bad = "def f(a):\n    x = torch.from_numpy(a).to(torch.float32)\n    y = torch.from_numpy(a)\n"
    good = "def f(a, d):\n    x = torch.from_numpy(a).to(d, torch.float32)\n"
    for src, want in ((bad, [False, False]), (good, [True])):
        tree = ast.parse(src)
        parents = _parents(tree)
        calls = [
            n
            for n in ast.walk(tree)
            if isinstance(n, ast.Call)
            and isinstance(n.func, ast.Attribute)
            and n.func.attr == "from_numpy"
        ]
        assert sorted(_moved_to_a_device(c, parents) for c in calls) == sorted(want)


# ---------------------------------------------------------------------------- the engines


def test_the_torch_engines_state_their_device(model):
    ve = TorchVehicleEngine(model, iter([]), vehicle_id=1, hmac_key=None, history=BEVHistory())
    ce = TorchCloudEngine(CloudPipeline(model), BEVHistory)
    try:
        assert ve.describe()["device"] == "cpu"
        assert ce.describe()["device"] == "cpu"
    finally:
        ve.close()
        ce.close()


# -------------------------------------------------------------------------------- on a GPU


@needs_cuda
def test_cuda_split_model_matches_the_cpu_in_fp32(model):
    gpu = build_model("test").to("cuda")
    inputs = model.example_inputs(seed=4)
    cpu_dets = model.run_cloud(model.run_local(inputs, 3, "fp32"), inputs.meta, 3)
    feats = gpu.run_local(inputs, 3, "fp32")
    assert feats.tensors["x"].device.type == "cuda"
    gpu_dets = gpu.run_cloud(feats, inputs.meta, 3)
    # the same boxes (class, centre within 1 m) up to float32/TF32 rounding on the GPU
    assert box_agreement(cpu_dets, gpu_dets, 40, 1.0) >= 0.9


@needs_cuda
def test_cuda_fp16_computes_in_half_and_fp8_sends_e4m3():
    gpu = build_model("test").to("cuda")
    inputs = gpu.example_inputs(seed=5)
    assert gpu.run_local(inputs, 2, "fp16").tensors["x"].dtype == torch.float16
    f8 = gpu.run_local(inputs, 2, "fp8")
    assert f8.tensors["x"].dtype == torch.float8_e4m3fn and f8.scales["x"] > 0


@needs_cuda
def test_cuda_pipelines_synchronise_and_keep_the_history_on_the_device():
    gpu = build_model("test").to("cuda")
    vp, cp = VehiclePipeline(gpu, vehicle_id=1), CloudPipeline(gpu)
    assert vp.stage_clock.synchronized and cp.stage_clock.synchronized
    hist = BEVHistory()
    try:
        for seed, ts in ((6, 0.0), (7, 0.5)):
            inputs = gpu.example_inputs(seed=seed)
            inputs = dataclasses.replace(
                inputs, meta=dataclasses.replace(inputs.meta, scene_token="s", timestamp=ts)
            )
            out = vp.process(inputs, 2, "fp8", seq=seed, capture_time=1.2e9)
            assert all(t.device.type == "cpu" for t in out.features.tensors.values())
            res = cp.process(out.frame.data, history=hist)
            assert res.timings["head"] > 0
    finally:
        vp.close()
        cp.close()
    assert hist.prev_bev.device.type == "cuda" and hist.resets == 0


@needs_cuda
def test_cuda_pipelines_and_device_memory(tmp_path):
    from common.profiling.profiler import run_profile

    settings = ProfileSettings(model="test", splits=(1, 2), frames=1, warmup=1, device="cuda")
    prof = run_profile(settings, tmp_path / "p.json")
    assert prof.source.device.startswith("cuda:0")
    for cfg in prof.configs:
        assert cfg.peak_memory_mb["vehicle_device"] > 0
        assert cfg.peak_memory_mb["cloud_device"] > 0
