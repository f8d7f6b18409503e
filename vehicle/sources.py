"""What the vehicle node reads besides the network: its key, its profile, its camera frames (endless
synthetic six-camera scenes, or the samples of a nuScenes dataroot in a loop), and the true uplink
bandwidth (the trace the link replays; ground truth for the oracle estimator and the telemetry)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from common.adaptation.profile import Profile, builtin_names, load_profile
from common.adaptation.traces import load_trace
from common.compute.shipped_profiles import default_profile
from common.datasets.nuscenes import NuScenesSource
from common.wire.auth import MIN_KEY_BYTES, read_key_hex
from common.wire.auth import vehicle_key as key_from_file
from common.wire.link_model import RateSchedule
from vehicle.settings import FALLBACK_PROFILE, VehicleSettings


def vehicle_key(s: VehicleSettings) -> bytes | None:
    """The vehicle's pre-shared key: ``--hmac-key`` (hex, or its environment variable),
    ``--hmac-key-file`` (hex in a private file) or its entry in ``--hmac-keys`` (a key file);
    None without any (``--insecure``). ``ValueError`` (one line) when more than one is given or
    the key is bad."""
    given = [x for x in (s.hmac_key, s.hmac_key_file, s.hmac_keys) if x is not None]
    if len(given) > 1:
        raise ValueError("give one of --hmac-key, --hmac-key-file and --hmac-keys")
    if s.hmac_keys is not None:
        return key_from_file(s.hmac_keys, s.vehicle_id)
    option, text = "--hmac-key", s.hmac_key
    if s.hmac_key_file is not None:
        option, text = f"--hmac-key-file {s.hmac_key_file}", read_key_hex(s.hmac_key_file)
    if text is None:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{option}: the key must be hex") from None
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"{option}: the key must be at least {MIN_KEY_BYTES} bytes")
    return key


def resolve_profile(
    name: str | None, warn: Callable[[str], None], model: str = "nano", engine: str = "torch"
) -> Profile:
    """The profile to use: ``name``, else the shipped one of ``model`` on ``engine``
    (:func:`~common.compute.shipped_profiles.default_profile`; for the emulated engine, the
    model's: what it emulates), else the paper's (warning)."""
    if name is not None:
        return load_profile(name)
    default = default_profile(model, engine, engine)
    if default in builtin_names():
        return load_profile(default)
    warn(
        f"vehicle: no {default} profile is shipped yet; using the paper's table "
        f"({FALLBACK_PROFILE}), whose numbers are not this machine's (online correction applies)"
    )
    return load_profile(FALLBACK_PROFILE)


def synthetic_frames(model: Any, seed: int, scene: str) -> Iterator[Any]:
    """Endless synthetic six-camera scenes: new images and pose every frame (``seed + i``)."""
    i = 0
    while True:
        inputs = model.example_inputs(seed=seed + i)
        yield replace(inputs, meta=replace(inputs.meta, scene_token=scene))
        i += 1


def dataset_frames(src: NuScenesSource) -> Iterator[Any]:
    """A world's or nuScenes' frames (:class:`~common.datasets.nuscenes.NuScenesFrame`, with their
    sample tokens), over and over."""
    while True:
        yield from src


def trace_bandwidth(
    path: Path, *, format: str | None, column: str | None, budget: float, loop: bool
) -> Callable[[float], float]:
    """The link's uplink rate (Mbit/s) ``t`` seconds after it started replaying the trace."""
    trace = load_trace(path, format=format, column=column)
    sched = RateSchedule.from_trace(trace, budget=budget, loop=loop)
    return lambda t: float(sched.rate_at(max(0.0, t))) / 1e6
