"""The ``onnx`` engine: the model's parts exported to ONNX and run by ONNX Runtime.

:class:`OnnxParts` is a :class:`~common.compute.parts.PartsRuntime`: per (part, split) it takes the
cached ONNX file (:mod:`common.compute.export`, exported on first use) and opens one
``InferenceSession`` with the configured provider: ``cpu`` (``CPUExecutionProvider``), ``cuda``
(``CUDAExecutionProvider``) or ``tensorrt`` (``TensorrtExecutionProvider``, then CUDA), each
falling back to the CPU for the operators it lacks; the session runs ``threads`` intra-op threads
(1 by default, as the nodes' torch). The engines are the torch engines' classes on a
:class:`~common.compute.parts.PartsModel`.

The cloud part runs one of two ways (``cloud_graph``):

- ``whole``: the exported cloud graph (blocks, neck, a dense BEV encoder, decoder) in one session:
  static shapes throughout, what a GPU deployment runs (the default with the cuda and tensorrt
  providers);
- ``split`` (the default with the cpu provider): the exported backbone graph (blocks k+1..n and the
  neck; in ONNX Runtime about 1.3x faster than torch eager on nano at split 3) in the session,
  then the BEV head in torch on the sparse query selection with the fused deformable attention
  kernel (:mod:`common.compute.fused_attention`): on this CPU the dense encoder costs about 2.4x
  the sparse one's sampling and ONNX Runtime's GridSample is no faster than torch's, so the
  whole graph is slower than torch eager there.

Precision, per engine (the transmitted formats are the same for every engine: the codec clips,
quantizes and compresses what the vehicle part outputs, so a vehicle on one engine talks to a
cloud on another):

======================  =========================================  ==============================
engine                  vehicle part computes in                   cloud part computes in
======================  =========================================  ==============================
``torch``               fp32 / fp16 / bf16 (fp8: bf16, e4m3 out)   fp32 (dequantized input)
``onnx`` (CPU)          fp32 at every precision; the output is     fp32
                        cast to fp16 or scaled to e4m3 for the
                        wire, as torch's
``onnx`` (CUDA, TRT)    fp32 graphs, as the CPU provider (fp16     fp32
                        graphs: the cache key's precision, not
                        written yet)
``torch-compiled``      fp32 at every precision (BatchNorm folded  fp32
                        into fp32 convolutions), cast as above
======================  =========================================  ==============================

So at fp16 and fp8 the ``onnx`` and ``torch-compiled`` vehicles transmit the fp32 result rounded
once (to fp16, or to e4m3 with one per-tensor scale), where the ``torch`` vehicle rounds at every
layer; the cloud cannot tell which, and the tests bound the difference.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.compute.export import default_cache_dir, export_part, weights_hash
from common.compute.fused_attention import install_fused
from common.compute.parts import SparseCloud, check_part, dense_copy

#: The ways to run the cloud part (see the module docstring).
CLOUD_GRAPHS = ("split", "whole")

PROVIDERS: dict[str, list[str]] = {
    "cpu": ["CPUExecutionProvider"],
    "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
}


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401  (optional dependency: the [onnx] extra)
    except ImportError:
        return False
    return True


def _ort():
    try:
        import onnxruntime  # optional dependency (the [onnx] extra), imported when first used
    except ImportError as e:
        raise ValueError("the onnx engine needs onnxruntime: pip install -e '.[onnx]'") from e
    return onnxruntime


def session(path: Path, provider: str = "cpu", threads: int = 1):
    """An ONNX Runtime session on ``path`` with ``provider`` (``ValueError`` if unavailable)."""
    ort = _ort()
    if provider not in PROVIDERS:
        raise ValueError(f"provider must be one of {', '.join(PROVIDERS)}, got {provider!r}")
    wanted = PROVIDERS[provider]
    if wanted[0] not in ort.get_available_providers():
        raise ValueError(
            f"onnxruntime here has no {wanted[0]} (available: "
            f"{', '.join(ort.get_available_providers())})"
        )
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=wanted)


class OnnxParts:
    """The parts on ONNX Runtime (see the module docstring)."""

    name = "onnx"

    def __init__(
        self,
        model: Any,
        *,
        provider: str = "cpu",
        threads: int = 1,
        cache_dir: Path | None = None,
        cloud_graph: str | None = None,
    ) -> None:
        if provider not in PROVIDERS:
            raise ValueError(f"provider must be one of {', '.join(PROVIDERS)}, got {provider!r}")
        cloud_graph = cloud_graph or ("split" if provider == "cpu" else "whole")
        if cloud_graph not in CLOUD_GRAPHS:
            raise ValueError(
                f"cloud_graph must be one of {', '.join(CLOUD_GRAPHS)}, got {cloud_graph!r}"
            )
        _ort()
        self.cloud_graph = cloud_graph
        self.model = dense_copy(model)
        self._head_model = None
        self.fused = "off"
        if cloud_graph == "split":  # the head runs in torch: a sparse copy, fused attention
            self._head_model = copy.deepcopy(model).eval()
            self._head_model._local_copies.clear()
            self.fused = install_fused(self._head_model, self.name)
        self._clouds: dict[int, Any] = {}  # split -> the cloud graph's inputs -> its outputs
        self.provider, self.threads = provider, threads
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.whash = weights_hash(self.model)
        self._sessions: dict[tuple[int, str], Any] = {}
        self.first_call_s: dict[str, float] = {}

    def _session(self, split: int, part: str):
        key = (int(split), part)
        if key not in self._sessions:
            self.prepare(split, part)
        return self._sessions[key]

    def prepare(self, split: int, part: str) -> float:
        """Export (or find in the cache) and open the part's session; the seconds it took."""
        key = (int(split), check_part(part))
        graph = "backbone" if part == "cloud" and self.cloud_graph == "split" else part
        if key in self._sessions:
            return 0.0
        t0 = time.perf_counter()
        res = export_part(self.model, split, graph, cache_dir=self.cache_dir, whash=self.whash)
        self._sessions[key] = session(res.path, self.provider, self.threads)
        if part == "cloud":  # the whole graph's session, or the backbone's then the torch head
            run = self._runner(self._sessions[key])
            whole = graph == "cloud"
            self._clouds[int(split)] = run if whole else SparseCloud(self._head_model, split, run)
        took = time.perf_counter() - t0
        self.first_call_s[f"{part}-{int(split)}"] = took
        return took

    def vehicle(self, split: int, images: torch.Tensor) -> list[torch.Tensor]:
        s = self._session(split, "vehicle")
        feed = {"images": np.ascontiguousarray(images.detach().cpu().numpy(), dtype=np.float32)}
        return [torch.from_numpy(o) for o in s.run(None, feed)]

    @staticmethod
    def _runner(s):
        names = [i.name for i in s.get_inputs()]

        def run(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
            feed = {
                n: np.ascontiguousarray(t.detach().cpu().numpy())
                for n, t in zip(names, inputs, strict=True)
            }
            return tuple(torch.from_numpy(o) for o in s.run(None, feed))

        return run

    def cloud(self, split: int, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        self.prepare(split, "cloud")
        with torch.inference_mode():
            return tuple(self._clouds[int(split)](*inputs))

    def backbone(self, split: int, tensors: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        """The ``backbone`` graph alone (blocks split+1..n and the neck: the split's tensors of
        one frame in, the neck's levels out): the session :meth:`cloud` runs with ``split``, its
        own session with ``whole``."""
        if self.cloud_graph == "split":
            self.prepare(split, "cloud")
            run = self._clouds[int(split)].backbone
        else:
            run = self._runner(self._session(split, "backbone"))
        with torch.inference_mode():
            return tuple(run(*tensors))

    def describe(self) -> dict[str, Any]:
        return {
            "runtime": self.name, "provider": self.provider, "threads": self.threads,
            "cache_dir": str(self.cache_dir), "weights": self.whash,
            "cloud_graph": self.cloud_graph, "fused_attention": self.fused,
        }  # fmt: skip
