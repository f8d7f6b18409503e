"""The shipped profile a run takes when it names none: the one measured for its model on its
engines (:data:`SHIPPED_PROFILES`), else the model's (:data:`MODEL_PROFILES`), else nano's.

One table for every node and command that needs a default (``bevsplit demo``, the vehicle node),
so that ``bevsplit vehicle run --model micro`` decides on micro's measured trade-offs, as the demo
does, rather than on another model's.
"""

from __future__ import annotations

from common.compute.base import FASTEST_ENGINES

#: The profile of a model without one of its own (and of the nano model on other engines).
DEFAULT_PROFILE = "nano-cpu"
#: The shipped profiles measured on this project's CPU, per (model, vehicle engine, cloud engine).
SHIPPED_PROFILES: dict[tuple[str, str, str], str] = {
    ("nano", "torch", "torch"): "nano-cpu",
    ("nano", *FASTEST_ENGINES): "nano-cpu-onnx",
    ("micro", "torch", "torch"): "micro-world-cpu",
    ("micro", *FASTEST_ENGINES): "micro-world-cpu-onnx",
}
#: Per model, the profile of other engines (``emulated``, ``torch-compiled``, mixed engines: the
#: vehicle's online correction adapts its stage times).
MODEL_PROFILES: dict[str, str] = {"nano": DEFAULT_PROFILE, "micro": "micro-world-cpu-onnx"}


def default_profile(model: str, vehicle_engine: str, cloud_engine: str) -> str:
    """The shipped profile measured with these engines, else the model's, else nano's."""
    key = (model, vehicle_engine, cloud_engine)
    return SHIPPED_PROFILES.get(key, MODEL_PROFILES.get(model, DEFAULT_PROFILE))
