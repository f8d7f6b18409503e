"""``bevsplit bench convs``: a model's backbone convolutions one at a time, per algorithm.

What float32 convolution costs on this machine, and how much a faster convolution algorithm could
take off the backbone: the convolutional half of the cloud part that ``bench engines`` measures
its bound against (``bound_vs_torch``) is these convolutions.

Each distinct convolution of the backbone (``nn.Conv2d`` modules, found by running the model's
backbone once on its example images; deformable convolutions are counted, not timed: they sample
off the grid, so no fast-convolution algorithm applies) is timed on the model's camera batch by:

- ``onnx``: ONNX Runtime's CPU kernels (MLAS), in a one-node graph with the session settings of the
  onnx engine, timed by its profiler (the ``Conv`` kernel alone, without the layout reorders a
  one-node graph adds): what the fastest engine runs the backbone with here.
- ``torch``: ``torch.nn.functional.conv2d`` (oneDNN on the CPU): what eager torch runs.
- ``winograd``: NNPACK's Winograd convolution as shipped in torch
  (``torch._nnpack_spatial_convolution``), for 3x3 stride-1 ungrouped undilated convolutions, where
  it applies; absent from a torch built without NNPACK.
- ``gemm``: the convolution's multiplications as one matrix product in torch (the im2col shape:
  output pixels x (input channels x kernel) x output channels): a reference rate for that shape,
  not a convolution (its time counts in no total).

Every rate is in the direct convolution's GFLOP/s (2 x its multiply-adds over the time), so an
algorithm that does fewer multiplications can show a rate above what the core's arithmetic
reaches. The error is each
output's largest absolute difference from a float64 convolution, over the largest output value.
The totals weigh each convolution by how often the backbone runs it: ``best`` is every convolution
on its fastest algorithm, and ``gain_vs_onnx`` what that would take off ONNX Runtime's, for the
whole backbone and per split for the vehicle part (the stem and blocks 1..k) and the cloud part's
backbone (blocks k+1..n).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bevsplit.benchmarks.report import BenchError, check_models, emit
from common.compute.onnx_engine import _ort, onnxruntime_available
from common.perception.model import build_model
from common.perception.model.dcn import ModulatedDeformConv2d

ALGORITHMS = ("onnx", "torch", "winograd", "gemm")


@dataclass(frozen=True)
class ConvShape:
    """One convolution of the backbone as it runs: its module's terms and its input's size."""

    stage: str  # the backbone's child it is in: conv1 (the stem), layer1..layer4
    cin: int
    cout: int
    kernel: int
    stride: int
    padding: int
    dilation: int
    groups: int
    batch: int
    height: int
    width: int

    def out_size(self) -> tuple[int, int]:
        span = self.dilation * (self.kernel - 1) + 1
        return tuple(  # type: ignore[return-value]
            (n + 2 * self.padding - span) // self.stride + 1 for n in (self.height, self.width)
        )

    def gflop(self) -> float:
        ho, wo = self.out_size()
        macs = self.cout * (self.cin // self.groups) * self.kernel**2 * ho * wo * self.batch
        return 2.0 * macs / 1e9

    def winograd_applies(self) -> bool:
        return self.kernel == 3 and self.stride == 1 and self.dilation == 1 and self.groups == 1


def _shape(stage: str, mod: Any, x: Any) -> ConvShape:
    if mod.padding_mode != "zeros" or isinstance(mod.padding, str):
        raise BenchError(f"convolution {mod} has a padding this bench does not time")
    terms = (mod.kernel_size[0], mod.stride[0], mod.padding[0], mod.dilation[0], mod.groups)
    return ConvShape(stage, mod.in_channels, mod.out_channels, *terms, *x.shape[:1], *x.shape[2:])


def backbone_convs(model: Any) -> tuple[list[tuple[int, ConvShape]], int]:
    """Every convolution the backbone runs on the model's example images (the vehicle part at the
    last block: the stem and every block), as (unit, shape) in the order run (unit 0 is the stem,
    unit i block i: a split k leaves units 0..k on the vehicle), and how many deformable
    convolutions it ran."""
    runs: list[tuple[int, ConvShape]] = []
    deform = Counter[str]()
    current = [0]  # the unit running now (set as each starts)
    hooks = [
        unit.register_forward_pre_hook(lambda *_, i=i: current.__setitem__(0, i))
        for i, unit in enumerate(model.img_backbone.units())
    ]
    for name, m in model.img_backbone.named_modules():
        if isinstance(m, ModulatedDeformConv2d):
            hooks.append(m.register_forward_hook(lambda *_: deform.update(["runs"])))
        elif isinstance(m, nn.Conv2d) and not name.endswith("conv_offset"):

            def hook(mod, args, _out, stage=name.split(".")[0]):
                runs.append((current[0], _shape(stage, mod, args[0])))

            hooks.append(m.register_forward_hook(hook))
    try:
        with torch.inference_mode():
            model.run_local(model.example_inputs(seed=0), model.num_blocks)
    finally:
        for h in hooks:
            h.remove()
    return runs, deform["runs"]


def _sums(convs: list[ConvShape], ms: dict[ConvShape, dict[str, float]]) -> dict[str, float]:
    """The time of ``convs`` (one entry per run) on each algorithm that computes every one of
    them, and ``best``: each on its fastest algorithm (those that some algorithm computes)."""
    common = set.intersection(*(set(ms[c]) for c in convs)) if convs else set()
    out = {a: sum(ms[c][a] for c in convs) for a in sorted(common)}
    out["best"] = sum(min(ms[c].values()) for c in convs if ms[c])
    return out


def split_totals(
    name: str, runs: list[tuple[int, ConvShape]], ms: dict[ConvShape, dict[str, float]],
    splits: tuple[int, ...],
) -> list[dict[str, Any]]:  # fmt: skip
    """Per split k and part (vehicle: units 0..k, cloud: the rest), ONNX Runtime's convolution
    time and the time with each convolution on its fastest algorithm."""
    rows = []
    for k in splits:
        for part, keep in (("vehicle", lambda u, k=k: u <= k), ("cloud", lambda u, k=k: u > k)):
            mine = [c for u, c in runs if keep(u)]
            sums = _sums(mine, ms)
            if not mine or "onnx" not in sums:
                continue
            rows.append({"model": name, "split": k, "part": part, "convs": len(mine),
                         "onnx_ms": sums["onnx"], "best_ms": sums["best"],
                         "gain_vs_onnx": sums["onnx"] / sums["best"]})  # fmt: skip
    return rows


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (allocations, kernel selection)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def _onnx_kernel_ms(c: ConvShape, w, b, x, *, threads: int, repeats: int):
    """ONNX Runtime's time for the convolution: the median of its ``Conv`` node's kernel time
    under the profiler (a one-node graph also reorders its input and output to and from the
    blocked layout; inside a model's graph those reorders are paid once, not per convolution),
    and its output (numpy in and out)."""
    from onnx import TensorProto, helper, numpy_helper

    ort = _ort()
    node = helper.make_node(
        "Conv", ["x", "w", "b"], ["y"], pads=[c.padding] * 4, strides=[c.stride] * 2,
        dilations=[c.dilation] * 2, group=c.groups,
    )  # fmt: skip
    shape = [c.batch, c.cin, c.height, c.width]
    graph = helper.make_graph(
        [node], "conv", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 10)
    with tempfile.TemporaryDirectory(prefix="bevsplit-convs-") as tmp:
        so = ort.SessionOptions()  # the onnx engine's settings (onnx_engine.session), profiled
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.enable_profiling, so.profile_file_prefix = True, str(Path(tmp) / "conv")
        s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        y = s.run(None, {"x": x})[0]  # warm-up; the output for the error
        for _ in range(repeats):
            s.run(None, {"x": x})
        events = json.loads(Path(s.end_profiling()).read_text())
    kernel_us = [
        e["dur"] for e in events if e.get("cat") == "Node"
        and e.get("name", "").endswith("_kernel_time")
        and e["args"].get("op_name") in ("Conv", "FusedConv")
    ]  # fmt: skip
    if len(kernel_us) < repeats:
        raise BenchError(f"ONNX Runtime's profile of {c} holds no Conv kernel per run")
    return float(np.median(kernel_us[-repeats:])) / 1e3, y


def measure(
    c: ConvShape, *, repeats: int, threads: int, algorithms: tuple[str, ...], seed: int = 0
):
    """One convolution on each algorithm that applies: ms, GFLOP/s and relative error."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(c.batch, c.cin, c.height, c.width, generator=g)
    fan_in = c.cin // c.groups * c.kernel**2
    w = torch.randn(c.cout, c.cin // c.groups, c.kernel, c.kernel, generator=g) / fan_in**0.5
    b = torch.randn(c.cout, generator=g)
    terms = dict(stride=c.stride, padding=c.padding, dilation=c.dilation, groups=c.groups)
    with torch.inference_mode():
        ref = F.conv2d(x.double(), w.double(), b.double(), **terms)
        scale = float(ref.abs().max()) or 1.0
        runs: dict[str, Any] = {"torch": lambda: F.conv2d(x, w, b, **terms)}
        if c.winograd_applies() and torch.backends.nnpack.is_available():
            pad = [c.padding] * 4
            runs["winograd"] = lambda: torch._nnpack_spatial_convolution(x, w, b, pad, [1, 1])
        ho, wo = c.out_size()
        a = torch.randn(c.batch * ho * wo, fan_in, generator=g)
        bm = torch.randn(fan_in, c.cout // c.groups, generator=g)
        gemm = lambda: a @ bm  # noqa: E731 (the grouped case: one group's product, rated as all)
        out: dict[str, dict[str, float]] = {}
        for name in algorithms:
            if name == "onnx":
                ms, y = _onnx_kernel_ms(
                    c, w.numpy(), b.numpy(), x.numpy(), threads=threads, repeats=repeats
                )
                err = float((torch.from_numpy(y).double() - ref).abs().max()) / scale
                out[name] = {"ms": ms, "gflops": c.gflop() / ms * 1e3, "rel_err": err}
            elif name == "gemm":
                ms = _median_ms(gemm, repeats) * c.groups
                out[name] = {"ms": ms, "gflops": c.gflop() / ms * 1e3}
            elif name in runs:
                err = float((runs[name]().double() - ref).abs().max()) / scale
                ms = _median_ms(runs[name], repeats)
                out[name] = {"ms": ms, "gflops": c.gflop() / ms * 1e3, "rel_err": err}
    return out


def run(
    *,
    json_out: Path | None,
    models: tuple[str, ...],
    repeats: int,
    threads: int,
    algorithms: tuple[str, ...] = ALGORITHMS,
    splits: tuple[int, ...] = (3, 8),
) -> None:
    bad = [a for a in algorithms if a not in ALGORITHMS]
    if bad or not algorithms:
        raise BenchError(f"--algorithms: expected some of {', '.join(ALGORITHMS)}, got {bad}")
    check_models(models)
    if "onnx" in algorithms and not onnxruntime_available():
        raise BenchError(
            "--algorithms onnx: onnxruntime is not installed (pip install -e '.[onnx]', or "
            "leave onnx out)"
        )
    torch.set_num_threads(threads)
    load_before = os.getloadavg()
    rows: list[dict[str, Any]] = []
    detail: list[dict[str, Any]] = []
    totals: list[dict[str, Any]] = []
    parts: list[dict[str, Any]] = []
    for name in models:
        model = build_model(name).eval()
        bad_k = [k for k in splits if not 1 <= k < model.num_blocks]
        if bad_k:
            raise BenchError(f"--splits: {bad_k} outside 1..{model.num_blocks - 1} for {name}")
        runs, deform = backbone_convs(model)
        shapes = Counter(c for _, c in runs)
        conv_ms: dict[ConvShape, dict[str, float]] = {}
        for c, count in shapes.items():
            res = measure(c, repeats=repeats, threads=threads, algorithms=algorithms)
            row: dict[str, Any] = {
                "model": name, "stage": c.stage, "count": count,
                "conv": f"{c.cin}->{c.cout} {c.kernel}x{c.kernel}/{c.stride}",
                "input": f"{c.batch}x{c.height}x{c.width}", "gflop": c.gflop(),
            }  # fmt: skip
            row.update({f"{a}_ms": r["ms"] for a, r in res.items()})
            convs = conv_ms[c] = {a: r["ms"] for a, r in res.items() if a != "gemm"}
            fastest = min(convs, key=convs.__getitem__) if convs else None
            row["fastest"] = fastest  # None: no asked-for algorithm computes this convolution
            if fastest is not None:
                row["fastest_gflops"] = res[fastest]["gflops"]
            if "gemm" in res:
                row["gemm_gflops"] = res["gemm"]["gflops"]
            if "winograd" in res:
                row["winograd_rel_err"] = res["winograd"]["rel_err"]
            rows.append(row)
            detail.append({**row, "algorithms": res})
        every = [c for _, c in runs]
        total = _sums(every, conv_ms)
        summary: dict[str, Any] = {"model": name, "convs": len(every),
                                   "deformable_untimed": deform}  # fmt: skip
        summary.update({f"{a}_total_ms": total[a] for a in ("onnx", "torch", "best") if a in total})
        if total.get("onnx") and total["best"] > 0:
            fast = _sums([c for c in every if c.winograd_applies()], conv_ms).get("onnx", 0.0)
            summary["winograd_share_of_onnx"] = fast / total["onnx"]
            summary["gain_vs_onnx"] = total["onnx"] / total["best"]
        totals.append(summary)
        parts += split_totals(name, runs, conv_ms, splits)
    extra = {
        "threads": threads,
        "repeats": repeats,
        "nnpack": bool(torch.backends.nnpack.is_available()),
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "totals": totals,
        "splits": parts,
        "detail": detail,  # each convolution's every algorithm: ms, GFLOP/s, error
    }
    emit(
        "backbone convolutions per algorithm (ms, direct-convolution GFLOP/s)",
        rows,
        json_out,
        extra,
    )
    emit("the backbone's convolutions in total (each weighed by its count)", totals, None)
    if parts:
        emit("per split and part: ONNX Runtime's convolutions against the fastest", parts, None)
    print(
        f"load average before {load_before[0]:.2f}, after {extra['loadavg_after'][0]:.2f} (1 min)"
    )
