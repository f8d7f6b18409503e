"""Measure the (split, precision) table on the hardware at hand and write it as a profile.

For every configuration the real pipeline runs on ``frames`` inputs after ``warmup`` more:
the vehicle part (:class:`~common.perception.pipeline.VehiclePipeline`: backbone to the split, clip, quantize,
compress) and the cloud part (:class:`~common.perception.pipeline.CloudPipeline`: verify and decompress, the rest
of the model, CPM encoding). Each component's mean, standard deviation and median go into the
profile, with the payload bits per frame (the encoded frame's size) and the peak resident memory
of the process during each side.

Device (``device``: cpu, cuda or cuda:N): the model computes there, timed with the device's
:class:`~common.perception.device.StageClock` (on a GPU, synchronised wall-clock reads: each
stage's time includes its kernels); on a GPU the profile also records torch's peak allocation on
the device per side (``peak_memory_mb``: ``vehicle_device``, ``cloud_device``) and
``source.description`` states what each precision computed in there (fp8: float16, or float8
where the GPU and torch run it).

Frames (``source``): the rendered world by default (the cached default world at the model's size,
or ``dataroot``), nuScenes (``dataroot``), or noise.

Accuracy (``accuracy``): the fidelity proxy of :mod:`common.datasets.fidelity` against the unsplit
fp32 model on the same inputs (``proxy``), or NDS (``nds``; ``auto`` picks it when a checkpoint is
given and the frames have ground truth): for every configuration the vehicle part, the codec as the
vehicle sends (clip, quantize, compress) and the cloud part run on ``samples`` frames of
``data_split`` in scene order, and nuscenes-devkit's DetectionEval scores exactly those samples
(:func:`common.datasets.accuracy.pooled_accuracy`), with a bootstrap standard error. On a rendered
world it is "NDS on the bevsplit world", which the profile's metric description says.

Payloads are wire bits: the message plus one fragment header per datagram
(:func:`common.wire.fragments.wire_bytes`), for datagrams of ``datagram_bytes`` (default 1400, the
vehicle's default); the profile records that size (``source.datagram_bytes``).
Downlink: nothing is sent here, so the profile records the CPM's size as ``downlink_payload_bits``
and a ``c2v`` component of 0 ms marked as not measured; the latency model uses the CPM size over the
downlink bandwidth when one is given (``bevsplit evaluate --down-mbps``); the vehicle corrects the
rest of the round trip online from what it measures.

The run is resumable: after every configuration the measurements so far go to ``OUT.partial.json``
with the settings; ``resume=True`` continues from it when the settings match.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.adaptation.keys import PRECISIONS, ConfigKey, Precision
from common.adaptation.profile import (
    AccuracyMetric,
    Component,
    ConfigProfile,
    Profile,
    Source,
    save_profile,
)
from common.codec.clipping import ClipConfig
from common.codec.compression import CompressionConfig
from common.codec.frame import CodecConfig
from common.compute.base import MODEL_ENGINES
from common.compute.runtimes import parts_model
from common.datasets.accuracy import FrameBoxes, pooled_accuracy
from common.datasets.fidelity import (
    PROXY_DESCRIPTION,
    PROXY_NAME,
    box_agreement,
    relative_error,
)
from common.datasets.ground_truth import ground_truth_with_attributes
from common.datasets.metric_names import NUSCENES_NDS, WORLD_NDS
from common.datasets.nuscenes import NuScenesSourceError
from common.perception.device import (
    DeviceError,
    StageClock,
    describe_device,
    parse_device,
    resolve_device,
)
from common.perception.model import BEVHistory, build_model
from common.perception.model.features import policy
from common.perception.pipeline import CloudPipeline, VehiclePipeline
from common.profiling.memory import peak_device_mb, peak_rss_mb, reset_peak_device, reset_peak_rss
from common.wire.fragments import (
    DEFAULT_DATAGRAM_BYTES,
    check_datagram_size,
    fragment_count,
    wire_bytes,
)
from common.world.build import read_world_info
from common.world.source import open_source

VEHICLE_COMPONENTS = ("backbone", "clip", "quantize", "compression")
CLOUD_COMPONENTS = ("decompression", "head", "cpm")
AGREEMENT_K = 100
AGREEMENT_RADIUS_M = 1.0


class ProfilerError(ValueError):
    """Bad profiler settings (names the option)."""


def parse_splits(text: str, num_blocks: int) -> list[int]:
    """``"1-5,8,12"`` -> [1, 2, 3, 4, 5, 8, 12], each within 1..num_blocks."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if lo > hi:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ProfilerError(f"--splits: cannot read {part!r} (use e.g. 1-5,8,12)") from None
    if not out:
        raise ProfilerError("--splits: no split given")
    bad = [k for k in out if not 1 <= k <= num_blocks]
    if bad:
        raise ProfilerError(f"--splits: {bad} outside 1..{num_blocks} for this model")
    return sorted(set(out))


@dataclass(frozen=True)
class ProfileSettings:
    model: str = "nano"
    checkpoint: str | None = None
    trust_checkpoint: bool = False  # unpickle a checkpoint weights_only refuses (trusted files)
    splits: tuple[int, ...] = (1, 2, 3, 4, 5)
    precisions: tuple[Precision, ...] = PRECISIONS
    codec: str = "zstd"
    level: int | None = None
    clip: tuple[float, float] | None = (10.0, 90.0)
    frames: int = 5
    warmup: int = 1
    threads: int = 1
    device: str = "cpu"
    source: str = (
        "world"  # common.world.source.SOURCES: world (default world or dataroot), noise, nuscenes
    )
    dataroot: str | None = None
    data_split: str | None = None  # scenes of the dataroot (timing frames and NDS samples)
    accuracy: str = (
        "auto"  # auto (NDS with a checkpoint and annotations, else the proxy), proxy, nds
    )
    samples: int | None = None  # frames scored for NDS (default: the timing frames)
    bootstrap: int = 50  # resamples of the NDS samples for its sampling error
    seed: int = 0
    datagram_bytes: int = DEFAULT_DATAGRAM_BYTES  # the payloads' wire bits assume this size
    engine: str = "torch"  # the vehicle part's compute engine (common.compute.base.MODEL_ENGINES)
    cloud_engine: str | None = None  # the cloud part's (None: the same as ``engine``)

    def __post_init__(self) -> None:
        for option, value in (("--engine", self.engine), ("--cloud-engine", self.cloud_engine)):
            if value is not None and value not in MODEL_ENGINES:
                raise ProfilerError(
                    f"{option} must be one of {', '.join(MODEL_ENGINES)}, got {value[:40]!r}"
                )
        if self.frames < 1:
            raise ProfilerError(f"--frames must be at least 1, got {self.frames}")
        if self.warmup < 0:
            raise ProfilerError(f"--warmup must be >= 0, got {self.warmup}")
        if self.threads < 1:
            raise ProfilerError(f"--threads must be at least 1, got {self.threads}")
        if self.source not in ("world", "noise", "nuscenes"):
            raise ProfilerError(
                f"--source must be world, noise or nuscenes, got {self.source[:40]!r}"
            )
        if self.source == "nuscenes" and not self.dataroot:
            raise ProfilerError("--source nuscenes needs --dataroot")
        if self.source == "noise" and self.dataroot:
            raise ProfilerError(
                "--source noise takes no --dataroot (give --source world or nuscenes)"
            )
        if self.accuracy not in ("auto", "proxy", "nds"):
            raise ProfilerError(
                f"--accuracy must be auto, proxy or nds, got {self.accuracy[:40]!r}"
            )
        if self.accuracy == "nds" and self.source == "noise":
            raise ProfilerError(
                "--accuracy nds needs frames with ground truth: --source world or nuscenes"
            )
        if self.accuracy == "nds" and self.checkpoint is None:
            raise ProfilerError("--accuracy nds needs --checkpoint (random weights detect nothing)")
        if self.samples is not None and self.samples < 1:
            raise ProfilerError(f"--samples must be at least 1, got {self.samples}")
        if self.bootstrap < 0:
            raise ProfilerError(f"--bootstrap must be >= 0, got {self.bootstrap}")
        try:
            parse_device(self.device, "--device")
        except DeviceError as exc:
            raise ProfilerError(str(exc)) from None
        bad = [p for p in self.precisions if p not in PRECISIONS]
        if bad or not self.precisions:
            raise ProfilerError(
                f"--precisions: expected {', '.join(PRECISIONS)}, got {list(self.precisions)}"
            )
        try:
            check_datagram_size(self.datagram_bytes)
        except ValueError as exc:
            raise ProfilerError(f"--datagram-bytes: {exc}") from None

    @property
    def engines(self) -> tuple[str, str]:
        """The (vehicle, cloud) compute engines."""
        return self.engine, self.cloud_engine or self.engine

    @property
    def uses_nds(self) -> bool:
        if self.accuracy == "auto":
            return self.source != "noise" and self.checkpoint is not None
        return self.accuracy == "nds"

    def key(self) -> dict[str, Any]:
        d = asdict(self)
        d["splits"] = list(self.splits)
        d["precisions"] = list(self.precisions)
        d["clip"] = list(self.clip) if self.clip else None
        return d


@dataclass
class Frame:
    inputs: Any
    token: str | None = None  # nuScenes sample token, for NDS


@dataclass
class Measurement:
    """Raw per-frame numbers of one configuration."""

    split: int
    precision: Precision
    ms: dict[str, list[float]] = field(default_factory=dict)
    payload_bits: list[float] = field(default_factory=list)
    cpm_bits: list[float] = field(default_factory=list)
    agreement: list[float] = field(default_factory=list)
    bev_rel_error: list[float] = field(default_factory=list)
    peak_vehicle_mb: float = 0.0
    peak_cloud_mb: float = 0.0
    peak_vehicle_device_mb: float | None = None  # torch's allocator on a CUDA device
    peak_cloud_device_mb: float | None = None
    nds: float | None = None
    nds_se: float | None = None  # bootstrap standard error over the NDS samples
    nds_samples: int = 0

    @property
    def key(self) -> ConfigKey:
        return ConfigKey.hybrid(self.split, self.precision)


# ------------------------------------------------------------------------------------ frames


def open_frames(settings: ProfileSettings, model: Any, max_frames: int | None):
    """The :class:`~common.datasets.nuscenes.NuScenesSource` of a world or nuScenes source (None
    for noise); the default world is rendered first when none is given."""
    try:
        return open_source(
            settings.source, model.config, Path(settings.dataroot) if settings.dataroot else None,
            split=settings.data_split, max_frames=max_frames,
        )  # fmt: skip
    except NuScenesSourceError as exc:
        raise ProfilerError(str(exc)) from None


def load_frames(settings: ProfileSettings, model: Any) -> list[Frame]:
    n = settings.frames + settings.warmup
    if settings.source == "noise":
        return [Frame(model.example_inputs(seed=settings.seed + i)) for i in range(n)]
    source = open_frames(settings, model, n)
    frames = [Frame(f.inputs, f.sample_token) for f in source]
    if len(frames) < n:
        raise ProfilerError(
            f"--dataroot has {len(frames)} samples; --frames {settings.frames} + warm-up "
            f"{settings.warmup} need {n}"
        )
    return frames


# ---------------------------------------------------------------------------------- profiler


class Profiler:
    """Runs the pipeline configuration by configuration on a fixed set of frames, on the model's
    device (``stage_clock``: the pipelines' timer, by default the device's)."""

    def __init__(
        self,
        settings: ProfileSettings,
        model: Any,
        frames: Sequence[Frame],
        compute: tuple[Any, Any] | None = None,
        *,
        stage_clock: StageClock | None = None,
    ) -> None:
        """``compute``: what the (vehicle, cloud) pipelines run (the model, or an engine's
        :class:`~common.compute.parts.PartsModel`); the references are the torch model's."""
        self.settings = settings
        self.model = model
        self.device = getattr(model, "device", None)
        self.frames = list(frames)
        codec = CodecConfig(
            clip=_clip_config(settings.clip),
            compression=CompressionConfig(codec=settings.codec, level=settings.level),
        )
        on_vehicle, on_cloud = (model, model) if compute is None else compute
        self.vehicle = VehiclePipeline(on_vehicle, codec, vehicle_id=1, stage_clock=stage_clock)
        self.cloud = CloudPipeline(on_cloud, stage_clock=stage_clock)
        self._history = BEVHistory
        self.references = [self._reference(f) for f in self.frames]

    def close(self) -> None:
        self.vehicle.close()
        self.cloud.close()

    def _reference(self, frame: Frame):
        hist = self._history()
        dets = self.model(frame.inputs, history=hist)
        return dets, _host(hist.prev_bev)

    def measure(
        self, split: int, precision: Precision, tick: Callable[[], None] | None = None
    ) -> Measurement:
        m = Measurement(split, precision, ms={c: [] for c in VEHICLE_COMPONENTS + CLOUD_COMPONENTS})
        dets_by_token = {}
        for i, frame in enumerate(self.frames):
            warm = i < self.settings.warmup
            reset_peak_rss()
            reset_peak_device(self.device)
            out = self.vehicle.process(
                frame.inputs, split, precision, seq=i, capture_time=time.time()
            )
            peak_v, peak_vd = peak_rss_mb(), peak_device_mb(self.device)
            reset_peak_rss()
            reset_peak_device(self.device)
            hist = self._history()
            res = self.cloud.process(out.frame.data, history=hist)
            peak_c, peak_cd = peak_rss_mb(), peak_device_mb(self.device)
            if not warm:
                for name, value in {**out.timings, **res.timings}.items():
                    m.ms[name].append(value)
                dgram = self.settings.datagram_bytes
                m.payload_bits.append(wire_bits(len(out.frame.data), dgram))
                m.cpm_bits.append(float(sum(wire_bits(len(s), dgram) for s in res.cpm)))
                ref_dets, ref_bev = self.references[i]
                m.agreement.append(
                    box_agreement(ref_dets, res.detections, AGREEMENT_K, AGREEMENT_RADIUS_M)
                )
                m.bev_rel_error.append(relative_error(_host(hist.prev_bev), ref_bev))
                m.peak_vehicle_mb = max(m.peak_vehicle_mb, peak_v)
                m.peak_cloud_mb = max(m.peak_cloud_mb, peak_c)
                m.peak_vehicle_device_mb = _max(m.peak_vehicle_device_mb, peak_vd)
                m.peak_cloud_device_mb = _max(m.peak_cloud_device_mb, peak_cd)
                if frame.token is not None:
                    dets_by_token[frame.token] = res.detections
            if tick:
                tick()
        if self.settings.uses_nds:
            m.nds, m.nds_se, m.nds_samples = self._nds(split, precision, tick)
        return m

    def _nds(self, split: int, precision: Precision, tick) -> tuple[float, float | None, int]:
        """NDS of the configuration on the NDS samples (in scene order, the cloud's BEV history
        carried from frame to frame as it is live), and its bootstrap standard error."""
        src = open_frames(self.settings, self.model, self.settings.samples)
        if src is None:
            raise ProfilerError("--accuracy nds needs frames with ground truth")
        hist = self._history()
        scored: list[FrameBoxes] = []
        for i, f in enumerate(src):
            out = self.vehicle.process(f.inputs, split, precision, seq=i, capture_time=time.time())
            res = self.cloud.process(out.frame.data, history=hist)
            gt, attrs = ground_truth_with_attributes(src.nusc, f.sample_token)
            scored.append(FrameBoxes(f.sample_token, res.detections, gt, attrs))
            if tick:
                tick()
        nds = pooled_accuracy(scored).nds
        rng = np.random.default_rng(self.settings.seed)
        boots = [
            pooled_accuracy([scored[j] for j in rng.integers(len(scored), size=len(scored))]).nds
            for _ in range(self.settings.bootstrap)
        ]
        se = float(np.std(boots, ddof=1)) if len(boots) > 1 else None
        return float(nds), se, len(scored)

    def nds_samples(self) -> int:
        """How many frames each configuration's NDS is scored on (0 without NDS)."""
        if not self.settings.uses_nds:
            return 0
        src = open_frames(self.settings, self.model, self.settings.samples)
        return len(src) if src is not None else 0


def _host(t: Any) -> Any:
    return t.to("cpu") if t is not None and t.device.type != "cpu" else t


def _max(a: float | None, b: float | None) -> float | None:
    return b if a is None else a if b is None else max(a, b)


def wire_bits(message_bytes: int, datagram_bytes: int = DEFAULT_DATAGRAM_BYTES) -> float:
    """Bits a message puts on the wire in datagrams of ``datagram_bytes``: its bytes plus one
    fragment header per datagram (what the link carries and the vehicle's bandwidth estimate
    counts)."""
    return wire_bytes(message_bytes, fragment_count(message_bytes, datagram_bytes)) * 8.0


def _clip_config(clip: tuple[float, float] | None) -> ClipConfig | None:
    return None if clip is None else ClipConfig(low=clip[0], high=clip[1])


# ------------------------------------------------------------------------------ to a profile


def _component(name: str, stage: str, values: list[float], note: str | None = None) -> Component:
    return Component(
        name=name,
        stage=stage,  # type: ignore[arg-type]
        mean_ms=statistics.fmean(values),
        std_ms=statistics.pstdev(values) if len(values) > 1 else None,
        median_ms=statistics.median(values),
        samples=len(values),
        note=note,
    )


def to_config(m: Measurement) -> ConfigProfile:
    comps = [_component(n, "local", m.ms[n]) for n in VEHICLE_COMPONENTS]
    comps += [_component(n, "cloud", m.ms[n]) for n in CLOUD_COMPONENTS]
    comps.append(
        Component(
            name="c2v",
            stage="downlink",
            mean_ms=0.0,
            note="not measured (no link in a profile run): the latency model uses "
            "downlink_payload_bits over the downlink bandwidth when one is given",
        )
    )
    accuracy = m.nds if m.nds is not None else statistics.fmean(m.agreement)
    fidelity = {
        "box_agreement": statistics.fmean(m.agreement),
        "bev_relative_error": statistics.fmean(m.bev_rel_error),
    }
    if m.nds is not None:
        fidelity["nds"] = m.nds
        fidelity["nds_samples"] = float(m.nds_samples)
        if m.nds_se is not None:
            fidelity["nds_standard_error"] = m.nds_se
    return ConfigProfile(
        split=m.split,
        precision=m.precision,  # type: ignore[arg-type]
        accuracy=accuracy,
        payload_bits=statistics.fmean(m.payload_bits),
        payload_bits_std=statistics.pstdev(m.payload_bits) if len(m.payload_bits) > 1 else None,
        downlink_payload_bits=statistics.fmean(m.cpm_bits),
        components=comps,
        peak_memory_mb=_peaks(m),
        fidelity=fidelity,
    )


def _peaks(m: Measurement) -> dict[str, float]:
    peaks = {"vehicle": m.peak_vehicle_mb, "cloud": m.peak_cloud_mb}
    if m.peak_vehicle_device_mb is not None:
        peaks["vehicle_device"] = m.peak_vehicle_device_mb
    if m.peak_cloud_device_mb is not None:
        peaks["cloud_device"] = m.peak_cloud_device_mb
    return peaks


def compute_dtypes(precisions: Sequence[str], device: Any = None) -> dict[str, str]:
    """What each precision computes in on ``device`` (the model's precision policy)."""
    return {p: str(policy(p, device).compute).removeprefix("torch.") for p in precisions}


def build_profile(
    settings: ProfileSettings,
    measurements: Sequence[Measurement],
    name: str,
    *,
    device: Any = None,
) -> Profile:
    """The profile of ``measurements``; ``device`` (a ``torch.device``; None: the settings'
    name, not looked up) is described in the source with what each precision computed in."""
    if settings.uses_nds:
        metric = AccuracyMetric(name="NDS", description=nds_description(settings, measurements))
    else:
        metric = AccuracyMetric(
            name=PROXY_NAME,
            description=PROXY_DESCRIPTION.format(k=AGREEMENT_K, r=AGREEMENT_RADIUS_M),
        )
    clip = f"percentile clip {settings.clip}" if settings.clip else "no clipping"
    where = describe_device(device) if device is not None else settings.device
    if settings.engines[0] == "torch":
        dtypes = compute_dtypes(settings.precisions, device)
        computed = ", ".join(f"{p} in {d}" for p, d in dtypes.items())
    else:  # onnx and torch-compiled run the vehicle part in float32, rounded once for the wire
        computed = (f"{', '.join(settings.precisions)} in float32 on the {settings.engines[0]} "
                    "engine, rounded once to the transmitted format")  # fmt: skip
    if where.startswith("cuda"):  # fp32 convolutions on a GPU may run in TF32 (torch's default)
        computed += f" (cuDNN TF32 for float32 convolutions: {torch.backends.cudnn.allow_tf32})"
    hardware = f"{platform.machine()} {_cpu_name()}".strip() + f", {_cpu_count()} CPUs"
    if where.startswith("cuda"):
        hardware += f", {where}"
    source = Source(
        kind="measurement",
        description=f"bevsplit profile: {settings.frames} frames per configuration after "
        f"{settings.warmup} warm-up, {settings.source} frames; computed on {where}: {computed}"
        + ("; fp8 is sent as float8_e4m3fn with a scale" if "fp8" in settings.precisions else ""),
        hardware=hardware,
        model=settings.model
        + ("" if settings.checkpoint else " (random weights)")
        + f", {settings.device}"
        + _engines_note(settings),
        checkpoint=settings.checkpoint,
        device=where,
        threads=settings.threads,
        codec=f"{clip} + {settings.codec}" + (f" level {settings.level}" if settings.level else ""),
        datagram_bytes=settings.datagram_bytes,
        date=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )
    return Profile(
        name=name,
        source=source,
        accuracy_metric=metric,
        configs=[to_config(m) for m in measurements],
        notes=[
            f"engines: vehicle {settings.engines[0]}, cloud {settings.engines[1]}; "
            f"torch {torch.__version__}, {settings.threads} thread(s); peak memory is the process's "
            "peak resident set during each side (model weights included)"
            + (
                "; vehicle_device and cloud_device: torch.cuda.max_memory_allocated during each "
                "side"
                if where.startswith("cuda")
                else ""
            ),
            "stage spreads combine component spreads as if independent",
        ],
    )


def nds_description(settings: ProfileSettings, measurements: Sequence[Measurement]) -> str:
    """What the profile's NDS is: on which world or dataset, split and number of samples."""
    n = max((m.nds_samples for m in measurements), default=0)
    root = settings.dataroot
    info = read_world_info(Path(root)) if root else None
    if settings.source == "world":
        where = (f"{WORLD_NDS} (seed {info.get('seed')})" if info
                 else f"{WORLD_NDS} (the default world)")  # fmt: skip
    else:
        where = f"{NUSCENES_NDS} ({Path(root).name if root else '?'})"
    split = f", split {settings.data_split}" if settings.data_split else ""
    return (f"{where}{split}, {n} samples per configuration, each sent as the vehicle sends it "
            "(clip, quantize, compress); nuscenes-devkit's DetectionEval (detection_cvpr_2019) "
            f"over exactly those samples; fidelity.nds_standard_error: bootstrap over the samples "
            f"({settings.bootstrap} resamples)")  # fmt: skip


def _cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, where ``platform.processor()`` is often
    empty); "" where neither says."""
    if platform.processor():
        return platform.processor()
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""
    for line in text.splitlines():
        if line.startswith("model name") and ":" in line:
            return line.split(":", 1)[1].strip()
    return ""


def _cpu_count() -> int:
    return os.cpu_count() or 1


# ------------------------------------------------------------------------------------ running


def partial_path(out: Path) -> Path:
    return out.with_name(out.name + ".partial.json")


def _load_partial(path: Path, settings: ProfileSettings) -> list[Measurement]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ProfilerError(f"--resume: cannot read {path}: {exc}") from None
    if data.get("settings") != settings.key():
        raise ProfilerError(
            f"--resume: {path} was made with other settings ({data.get('settings')}); "
            "rerun without --resume or with the same options"
        )
    return [Measurement(**m) for m in data.get("done", [])]


def _save_partial(path: Path, settings: ProfileSettings, done: list[Measurement]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"settings": settings.key(), "done": [asdict(m) for m in done]}))
    tmp.replace(path)


def _engines_note(settings: ProfileSettings) -> str:
    vehicle, cloud = settings.engines
    if vehicle == cloud:
        return "" if vehicle == "torch" else f", {vehicle} engine"
    return f", {vehicle} engine on the vehicle, {cloud} in the cloud"


def _computes(settings: ProfileSettings, model: Any) -> tuple[Any, Any]:
    """What the vehicle and the cloud pipelines run (one runtime per engine)."""
    made: dict[str, Any] = {"torch": model}
    for engine in settings.engines:
        if engine not in made:
            made[engine] = parts_model(model, engine, threads=settings.threads)
    return made[settings.engines[0]], made[settings.engines[1]]


def configurations(settings: ProfileSettings) -> list[tuple[int, Precision]]:
    return [(k, q) for q in settings.precisions for k in settings.splits]


def run_profile(
    settings: ProfileSettings,
    out: Path,
    *,
    resume: bool = False,
    name: str | None = None,
    progress: Callable[[int], Callable[[], None]] | None = None,
) -> Profile:
    """Profile every configuration and write the profile to ``out``.

    ``progress(total_steps)`` returns a function called once per frame processed.
    """
    try:
        device = resolve_device(settings.device, "--device")
    except DeviceError as exc:
        raise ProfilerError(str(exc)) from None
    torch.set_num_threads(settings.threads)
    model = build_model(
        settings.model, checkpoint=settings.checkpoint, trust_checkpoint=settings.trust_checkpoint
    ).to(device)
    splits = parse_splits(",".join(map(str, settings.splits)), model.num_blocks)
    settings = ProfileSettings(**{**asdict(settings), "splits": tuple(splits)})
    part = partial_path(out)
    done = _load_partial(part, settings) if resume and part.exists() else []
    have = {(m.split, m.precision) for m in done}
    todo = [c for c in configurations(settings) if c not in have]
    frames = load_frames(settings, model)
    profiler = Profiler(settings, model, frames, _computes(settings, model))
    tick = progress(len(todo) * (len(frames) + profiler.nds_samples())) if progress else None
    try:
        for split, precision in todo:
            done.append(profiler.measure(split, precision, tick))
            out.parent.mkdir(parents=True, exist_ok=True)
            _save_partial(part, settings, done)
    finally:
        profiler.close()
    order = {c: i for i, c in enumerate(configurations(settings))}
    done.sort(key=lambda m: order[(m.split, m.precision)])
    profile = build_profile(settings, done, name or out.stem, device=device)
    save_profile(profile, out)
    part.unlink(missing_ok=True)
    return profile
