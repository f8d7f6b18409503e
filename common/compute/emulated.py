"""The ``emulated`` engine: a profile's stage times, payload and reply sizes, and accuracy, with real
frames and real CPMs, and no model.

**Stage times.** Each of a configuration's components is drawn on its own from a log-normal
distribution with the component's mean and standard deviation (exactly: a log-normal's mean and
spread are matched, and it is never negative), from a seeded ``numpy`` generator. Where a profile
states no spread for a component (the paper's onboard rows), the engine assumes a coefficient of
variation of :data:`DEFAULT_CV` (10 %); a component of mean 0 takes no time, one of spread 0 takes
exactly its mean. The engine's :meth:`~EmulatedVehicleEngine.describe` (the run's summary) states
this. The vehicle draws the ``local`` components (hybrid) or the onboard row's ``local``
components and its ``cpm`` component (onboard); the cloud draws the ``cloud`` components of the
frame's configuration. ``uplink`` and ``downlink`` components are transfer times: the link (live
or modelled) makes those.

**Frames.** The vehicle's frame is a frame of the codec's wire format
(:class:`common.codec.frame.FrameEncoder`, no clipping, no compression) holding one tensor
``emulated_<precision>`` of zeros, sized so that the frame on the wire (the frame plus one fragment
header per datagram of the profile's ``datagram_bytes``, or the frame alone when the profile states
none, as the paper's does) is the configuration's ``payload_bits``, within
:data:`SIZE_SLACK_BYTES` (the sizes a frame can have step by an element, by a fragment header where
one byte more needs another datagram, and by a chunk-table entry where one element more starts
another chunk: 43 bytes at most over the shipped profiles). It is
signed with the vehicle's key, so the cloud's checks (vehicle id, seq, HMAC, reassembly) apply as
they do to a model's frames; the cloud decodes it with a :class:`~common.codec.frame.FrameDecoder`
whose allowed shapes are exactly these tensors (:func:`emulated_limits`), and runs no model.

**Replies.** The CPM is a real ETSI CPM (:func:`common.perception.cpm.encode_cpm`) of a station at
the map origin with N fixed synthetic objects, N chosen once per size (the largest whose segments
together are at most the configuration's ``downlink_payload_bits``; :data:`DEFAULT_CPM_OBJECTS`
objects where the profile states no downlink size, as the paper's does).

**Accuracy** is the profile's: the vehicle's controller reads it from the same profile.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from common.adaptation.keys import ConfigKey
from common.adaptation.profile import Component, ConfigProfile, Profile
from common.codec.compression import CompressionConfig
from common.codec.frame import (
    CodecConfig,
    EncodedTensors,
    FrameDecoder,
    FrameEncoder,
    FrameLimits,
)
from common.codec.tag_memo import TagMemo
from common.compute.base import CloudFailure, CloudResult, LocalResult, OnboardResult
from common.compute.stamped_frames import FrameTemplate
from common.perception.cpm import StationState, encode_cpm
from common.perception.cpm.timestamp import TIMESTAMP_ITS_MAX, timestamp_its_from_unix
from common.perception.detections import Detections
from common.perception.pipeline import DEFAULT_ORIGIN
from common.wire.fragments import fragment_count, wire_bytes

#: Coefficient of variation assumed for a component whose profile states no spread.
DEFAULT_CV = 0.10
#: Objects in the CPM where the profile states no downlink size.
DEFAULT_CPM_OBJECTS = 20
#: The most objects a sized CPM holds (its segments carry at most 255 each).
MAX_CPM_OBJECTS = 4096
TENSOR_PREFIX = "emulated_"
_ITEMSIZE = {"fp32": 4, "fp16": 2, "fp8": 1}
_CODEC = CodecConfig(clip=None, compression=CompressionConfig(codec="none"))
_META = {"engine": "emulated"}
_SIZING_KEY = bytes(32)  # sizes a signed frame (a tag is as long whatever the key)


# ------------------------------------------------------------------------------------ stage times


def lognormal_params(mean: float, std: float) -> tuple[float, float]:
    """``(mu, sigma)`` of the log-normal distribution with this mean and standard deviation."""
    sigma2 = math.log1p((std / mean) ** 2)
    return math.log(mean) - sigma2 / 2.0, math.sqrt(sigma2)


def spread_ms(c: Component, default_cv: float = DEFAULT_CV) -> float:
    """The standard deviation drawn for ``c``: the profile's, else ``default_cv`` of its mean."""
    return c.std_ms if c.std_ms is not None else default_cv * c.mean_ms


class StageSampler:
    """Draws components' times (ms) from ``rng`` (see the module docstring)."""

    def __init__(self, rng: np.random.Generator, default_cv: float = DEFAULT_CV) -> None:
        if not 0 <= default_cv < 10:
            raise ValueError(f"default_cv {default_cv} outside [0, 10)")
        self.rng = rng
        self.default_cv = default_cv
        # Per component (by identity, the component kept): its constant time, or (mu, sigma).
        self._params: dict[int, tuple[Component, float | None, float, float]] = {}

    def _terms(self, c: Component) -> tuple[Component, float | None, float, float]:
        std = spread_ms(c, self.default_cv)
        if c.mean_ms == 0 or std == 0:
            return c, float(c.mean_ms), 0.0, 0.0
        mu, sigma = lognormal_params(c.mean_ms, std)
        return c, None, mu, sigma

    def draw(self, c: Component) -> float:
        terms = self._params.get(id(c))
        if terms is None or terms[0] is not c:
            terms = self._terms(c)
            if len(self._params) < 4096:
                self._params[id(c)] = terms
        _, const, mu, sigma = terms
        if const is not None:
            return const
        return float(self.rng.lognormal(mu, sigma))

    def draw_all(self, components: list[Component]) -> dict[str, float]:
        return {c.name: self.draw(c) for c in components}


def _seconds(timings: Mapping[str, float]) -> float:
    return math.fsum(timings.values()) / 1e3


def _describe(profile: Profile, sampler: StageSampler, seed: int) -> dict[str, Any]:
    return {
        "name": "emulated",
        "profile": profile.name,
        "seed": seed,
        "distribution": "lognormal (each component's mean and std)",
        "default_cv": sampler.default_cv,
        "default_cv_applies_to": sorted(
            {f"{c.key}:{m.name}" for c in profile.configs for m in c.components if m.std_ms is None}
        ),
    }


# ----------------------------------------------------------------------------------------- frames


def target_frame_bytes(profile: Profile, config: ConfigProfile) -> int:
    """Frame length whose wire size is ``config.payload_bits`` (see the module docstring), or the
    nearest that exists: a frame that fills its datagrams exactly is followed by one whose next
    byte adds a datagram, and with it a fragment header, so the wire sizes just above a whole
    number of full datagrams are not made by any frame (the nearest is then at most half a header
    away)."""
    want = max(1, round(config.payload_bits / 8))
    dgram = profile.source.datagram_bytes
    if dgram is None:
        return want
    seen = {want}
    n = want
    for _ in range(8):  # the fragment count settles in a step or two, or swings between two
        n = max(1, want - (wire_bytes(n, fragment_count(n, dgram)) - n))
        if n in seen:
            break
        seen.add(n)
    # Every length within a fragment header of those met (which straddle the datagram count
    # whose boundary ``want`` falls at): the nearest wire size wins, the shorter of equals.
    reach = wire_bytes(1, 1)  # one byte and one header
    near = {m for k in seen for m in range(k - reach, k + reach + 1) if m >= 1}
    return min(near, key=lambda m: (abs(frame_wire_bytes(profile, m) - want), m))


def frame_wire_bytes(profile: Profile, frame_len: int) -> int:
    """What a frame of ``frame_len`` bytes counts as against a profile's payload."""
    dgram = profile.source.datagram_bytes
    return frame_len if dgram is None else wire_bytes(frame_len, fragment_count(frame_len, dgram))


@dataclass(frozen=True)
class _Features:
    """What :class:`FrameEncoder` takes (``FeaturesLike``): one tensor of zeros."""

    split: int
    precision: str
    tensors: Mapping[str, Any]
    scales: Mapping[str, float] = field(default_factory=dict)


def tensor_name(precision: str) -> str:
    return TENSOR_PREFIX + precision


def _hybrid(profile: Profile) -> list[ConfigProfile]:
    return [c for c in profile.configs if c.mode == "hybrid"]


class FrameSizer:
    """Element counts per hybrid configuration so that its frames have the profile's size."""

    def __init__(self, profile: Profile, encoder: FrameEncoder) -> None:
        self.profile = profile
        self.encoder = encoder
        self._elements: dict[ConfigKey, int] = {}
        self._tensors: dict[tuple[ConfigKey, int], EncodedTensors] = {}

    def share(self, other: FrameSizer) -> None:
        """Use ``other``'s element counts and quantized tensors (neither depends on the vehicle
        or its key: the frames are sealed per vehicle)."""
        self._elements = other._elements
        self._tensors = other._tensors

    def elements(self, config: ConfigProfile) -> int:
        n = self._elements.get(config.key)
        if n is None:
            n = self._elements[config.key] = self._calibrate(config)
            # The calibration's other sizes are never sent: keep only the tensors of this one.
            for k in [k for k in self._tensors if k[0] == config.key and k[1] != n]:
                del self._tensors[k]
        return n

    def tensors(self, config: ConfigProfile, n: int) -> EncodedTensors:
        """The payload of ``n`` zeros, quantized once per (configuration, size)."""
        assert config.split is not None
        tensors = self._tensors.get((config.key, n))
        if tensors is None:
            zeros = {tensor_name(config.precision): np.zeros(n, np.float32)}
            tensors = self.encoder.encode_tensors(_Features(config.split, config.precision, zeros))
            self._tensors[(config.key, n)] = tensors
        return tensors

    def encode(self, config: ConfigProfile, n: int, **frame: Any) -> bytes:
        """A frame of ``n`` zeros: the tensors are quantized once per (configuration, size) and
        every frame sealed on its own (its header, seq, times and tag: a complete, signed frame)."""
        return self.encoder.seal(self.tensors(config, n), meta=_META, **frame).data

    def _calibrate(self, config: ConfigProfile) -> int:
        target = target_frame_bytes(self.profile, config)
        size = _ITEMSIZE[config.precision]
        n = 1
        for _ in range(6):  # the header grows with the chunk table: a few steps
            got = len(self.encode(config, n, **_CALIBRATION_FRAME))
            step = (target - got) // size
            if step == 0 or (n == 1 and step < 0):
                break
            n = max(1, n + step)
        # Near a datagram boundary one element more or less moves the frame by a fragment header:
        # of the counts around, the one whose frame is nearest the profile's payload on the wire.
        want = config.payload_bits / 8
        return min(
            range(max(1, n - 2), n + 3),
            key=lambda m: (abs(self._wire(config, m) - want), m),
        )

    def _wire(self, config: ConfigProfile, n: int) -> int:
        return frame_wire_bytes(self.profile, len(self.encode(config, n, **_CALIBRATION_FRAME)))


#: How far a frame's size on the wire may be from its configuration's payload (see the module
#: docstring).
SIZE_SLACK_BYTES = 64

#: Header values of the calibration frames: as wide in msgpack as a live frame's.
_CALIBRATION_FRAME = {
    "vehicle_id": 1 << 31,
    "seq": 1 << 62,
    "capture_time": 1.7e9,
    "send_time": 1.7e9,
}


def emulated_limits(
    profile: Profile,
    *,
    authenticated: bool,
    base: FrameLimits | None = None,
    sizer: FrameSizer | None = None,
) -> FrameLimits:
    """``base`` (default limits) with the allowed shapes of the emulated frames of ``profile``.

    The shapes come from the profile's payloads, as the vehicle's engine sizes them: with an HMAC
    tag when ``authenticated`` (a cloud with keys), else with a CRC. ``sizer``: a vehicle engine's
    sizes to read them from (``engine.frames``, of this profile and as ``authenticated``: a
    signing engine for a cloud with keys), instead of sizing every frame again."""
    own = sizer is None
    if sizer is None:
        sizer = FrameSizer(
            profile, FrameEncoder(_CODEC, hmac_key=_SIZING_KEY if authenticated else None)
        )
    elif sizer.profile is not profile or (sizer.encoder.hmac_key is not None) != authenticated:
        raise ValueError("the sizer must size this profile's frames, signed as authenticated")
    try:
        shapes = {
            (c.split, tensor_name(c.precision)): (sizer.elements(c),)
            for c in _hybrid(profile)
            if c.split is not None
        }
    finally:
        if own:
            sizer.encoder.close()
    b = base or FrameLimits()
    return FrameLimits(
        max_header_bytes=b.max_header_bytes, max_meta_bytes=b.max_meta_bytes,
        max_payload_bytes=b.max_payload_bytes, max_raw_bytes=b.max_raw_bytes,
        max_tensors=b.max_tensors, max_ndim=b.max_ndim, max_split=b.max_split,
        max_depth=b.max_depth, allowed_shapes=shapes,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------- CPMs


def _objects(n: int) -> Detections:
    """``n`` fixed synthetic boxes around the station (cars on a grid, headings varied)."""
    rng = np.random.default_rng(12)
    return Detections(
        centers=np.column_stack(
            [rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-1.0, 1.0, n)]
        ),
        sizes=np.column_stack(
            [rng.uniform(1.6, 2.2, n), rng.uniform(3.8, 5.2, n), rng.uniform(1.4, 1.9, n)]
        ),
        yaw=rng.uniform(-math.pi, math.pi, n),
        velocity=rng.uniform(-10, 10, (n, 2)),
        scores=rng.uniform(0.3, 1.0, n),
        labels=rng.integers(0, 10, n),
    )


def _station(station_id: int, capture_time: float) -> StationState:
    return StationState(
        station_id=station_id,
        latitude_deg=DEFAULT_ORIGIN[0],
        longitude_deg=DEFAULT_ORIGIN[1],
        altitude_m=DEFAULT_ORIGIN[2],
        heading_deg=0.0,
        reference_time=datetime.fromtimestamp(float(capture_time), tz=UTC),
    )


#: Two capture times the templates are found from (their reference times differ in many bits).
_PROBE_TIMES = (1_700_000_000.0, 1_712_345_678.901)
CPM_TIME_BITS = TIMESTAMP_ITS_MAX.bit_length()


class CpmTemplate:
    """One station's CPM of fixed objects, re-stamped per frame.

    Between two frames of the same objects and station only the management container's
    ``referenceTime`` differs: a constrained INTEGER, so UPER writes it as a fixed-width field at a
    fixed bit offset of every segment. The template encodes the CPM at two probe times, finds that
    field in each segment (where the probes' values sit, with no other bit differing), and writes
    each frame's TimestampIts there. It checks itself once against a third, fresh encode and falls
    back to encoding every CPM where the layout is not so (then :meth:`stamp` just encodes).
    """

    def __init__(self, encode: Callable[[float], list[bytes]]) -> None:
        self._encode = encode
        a, b = (encode(t) for t in _PROBE_TIMES)
        ta, tb = (timestamp_its_from_unix(t) for t in _PROBE_TIMES)
        self._segments: list[tuple[int, int, int]] | None = []  # (int value, bits, shift)
        if len(a) != len(b) or any(len(x) != len(y) for x, y in zip(a, b, strict=True)):
            self._segments = None
        else:
            for x, y in zip(a, b, strict=True):
                shift = _field_shift(x, y, ta, tb)
                if shift is None:
                    self._segments = None
                    break
                value = int.from_bytes(x, "big") & ~(_MASK << shift)
                self._segments.append((value, len(x), shift))
        check = _PROBE_TIMES[0] + 4321.5
        if self._segments is not None and self.stamp(check) != encode(check):
            self._segments = None

    def time_offsets(self) -> list[int] | None:
        """Per segment, the bit offset (from the first bit) of the reference time; None when the
        template encodes every CPM."""
        if self._segments is None:
            return None
        return [8 * n - shift - CPM_TIME_BITS for _, n, shift in self._segments]

    @property
    def stamped(self) -> bool:
        """Whether frames are re-stamped (else each is encoded)."""
        return self._segments is not None

    def stamp(self, capture_time: float) -> list[bytes]:
        if self._segments is None:
            return self._encode(capture_time)
        ts = timestamp_its_from_unix(capture_time)
        return [(v | (ts << sh)).to_bytes(n, "big") for v, n, sh in self._segments]


_MASK = (1 << CPM_TIME_BITS) - 1


def _field_shift(x: bytes, y: bytes, tx: int, ty: int) -> int | None:
    """The shift of the only field where ``x`` holds ``tx`` and ``y`` holds ``ty`` (and every
    other bit is equal), or None."""
    xi, yi = int.from_bytes(x, "big"), int.from_bytes(y, "big")
    for shift in range(8 * len(x) - CPM_TIME_BITS + 1):
        if (xi >> shift) & _MASK == tx and (yi >> shift) & _MASK == ty:
            outside = ~(_MASK << shift)
            if xi & outside == yi & outside:
                return shift
    return None


def cpm_time_offset() -> int | None:
    """The bit offset of the reference time in the emulated engines' CPMs (every segment's: the
    containers before it are of fixed width), or None where it cannot be found."""
    sizer = CpmSizer()
    offsets = CpmTemplate(lambda t: sizer._encode(1, 1, t)).time_offsets()
    return offsets[0] if offsets else None


class CpmSizer:
    """CPMs of a given total size: the object count per size is found once, by bisection."""

    def __init__(self, max_bytes: int | None = None) -> None:
        self.max_bytes = max_bytes
        self._counts: dict[int | None, int] = {}
        self._templates: dict[tuple[int, int], CpmTemplate] = {}
        self._all = _objects(MAX_CPM_OBJECTS)
        self.shared = False  # sizes and templates taken from another sizer (share)

    def share(self, other: CpmSizer) -> None:
        """Use ``other``'s object counts per size and its templates (per objects and station):
        neither depends on anything but the sizer's bound."""
        if other.max_bytes != self.max_bytes:
            raise ValueError("a sizer shares only with one of the same max_bytes")
        self._counts = other._counts
        self._templates = other._templates
        self._all = other._all
        self.shared = True

    def _dets(self, n: int) -> Detections:
        a = self._all
        return Detections(
            a.centers[:n], a.sizes[:n], a.yaw[:n], a.velocity[:n], a.scores[:n], a.labels[:n]
        )

    def encode(self, n: int, station_id: int, capture_time: float) -> list[bytes]:
        """The CPM of ``n`` objects of ``station_id`` at ``capture_time``: encoded once per
        (objects, station) and re-stamped with each frame's reference time (:class:`CpmTemplate`),
        the bytes :func:`encode_cpm` gives."""
        template = self._templates.get((n, station_id))
        if template is None:
            template = CpmTemplate(lambda t: self._encode(n, station_id, t))
            self._templates[(n, station_id)] = template
        return template.stamp(capture_time)

    def _encode(self, n: int, station_id: int, capture_time: float) -> list[bytes]:
        return encode_cpm(
            self._dets(n), _station(station_id, capture_time), max_bytes=self.max_bytes
        )

    def objects_for(self, target_bytes: int | None) -> int:
        """Objects for CPMs of at most ``target_bytes`` in all (at least one object)."""
        n = self._counts.get(target_bytes)
        if n is None:
            n = self._counts[target_bytes] = self._search(target_bytes)
        return n

    def _search(self, target: int | None) -> int:
        if target is None:
            return DEFAULT_CPM_OBJECTS
        lo, hi = 1, MAX_CPM_OBJECTS  # the answer is in [lo, hi]
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if sum(map(len, self._encode(mid, 1, 1.7e9))) <= target:
                lo = mid
            else:
                hi = mid - 1
        return lo


def downlink_bytes(config: ConfigProfile) -> int | None:
    bits = config.downlink_payload_bits
    return None if bits is None else round(bits / 8)


# ---------------------------------------------------------------------------------------- engines


def _config(profile: Profile, key: ConfigKey) -> ConfigProfile | None:
    return next((c for c in profile.configs if c.key == key), None)


class _Rows:
    """A profile's rows by (split, precision), and their components of a stage, looked up once
    (the profile is frozen): the engines ask for them per frame."""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self._rows: dict[tuple[int | None, str | None], ConfigProfile] = {}
        self._stages: dict[tuple[ConfigKey, tuple[str, ...]], list[Component]] = {}

    def find(self, split: int | None, precision: str | None) -> ConfigProfile | None:
        c = self._rows.get((split, precision))
        if c is None:
            c = _config(self.profile, ConfigKey(split, precision))  # type: ignore[arg-type]
            if c is not None:  # only the profile's rows are kept (a bounded memory)
                self._rows[(split, precision)] = c
        return c

    def components(self, c: ConfigProfile, *names: str) -> list[Component]:
        """``c``'s components of stage ``names[0]`` or named one of ``names[1:]``, in order."""
        key = (c.key, names)
        comps = self._stages.get(key)
        if comps is None:
            stage, rest = names[0], names[1:]
            comps = [m for m in c.components if m.stage == stage or m.name in rest]
            self._stages[key] = comps
        return comps


class EmulatedVehicleEngine:
    """The vehicle side (see the module docstring); ``seed`` seeds its stage times."""

    name = "emulated"

    def __init__(
        self,
        profile: Profile,
        *,
        vehicle_id: int,
        hmac_key: bytes | None,
        seed: int,
        default_cv: float = DEFAULT_CV,
        sizes_from: EmulatedVehicleEngine | None = None,
        stamped_frames: bool = False,
        tag_memo: TagMemo | None = None,
    ) -> None:
        self.profile = profile
        self.vehicle_id = vehicle_id
        self.seed = seed
        self.sampler = StageSampler(np.random.default_rng([seed, vehicle_id]), default_cv)
        self.encoder = FrameEncoder(_CODEC, hmac_key=hmac_key)
        self.frames = FrameSizer(profile, self.encoder)
        if sizes_from is not None:  # another vehicle's engine of the same profile: its sizes
            if sizes_from.profile is not profile:
                raise ValueError("sizes_from must run the same profile")
            self.frames.share(sizes_from.frames)
        self.cpms = CpmSizer()
        if sizes_from is not None:
            self.cpms.share(sizes_from.cpms)
        # With stamped_frames (the simulator): frames re-stamped from a template per
        # (configuration, size), their tag computed when a slice first reaches it.
        self.stamped_frames = stamped_frames
        self.tag_memo = tag_memo  # the stamped frames' tags, for the simulated cloud's decoder
        self._templates: dict[tuple[ConfigKey, int], FrameTemplate] = {}
        self._rows = _Rows(profile)

    def prepare(self) -> bool:
        return False  # nothing to capture

    def warmup(self) -> None:
        """Size every enabled configuration's frame and the onboard CPMs now, not mid-run."""
        for c in self.profile.active():
            if c.mode == "hybrid":
                self.frames.elements(c)
        for c in self.profile.configs:
            if c.mode == "onboard":
                self.cpms.objects_for(downlink_bytes(c))
        if not self.cpms.shared:  # else the engine shared with has done it
            self.cpms.encode(1, self.vehicle_id, 1.7e9)  # loads the ASN.1 compiler

    def _find(self, split: int | None, precision: str) -> ConfigProfile:
        c = self._rows.find(split, precision)
        if c is None:
            raise ValueError(
                f"profile {self.profile.name} has no configuration {split},{precision}"
            )
        return c

    def _onboard_row(self, precision: str | None) -> ConfigProfile:
        """The onboard row of ``precision``; for the fallback (None), the first onboard row of
        the profile (file order: the paper's lists fp32 first)."""
        if precision is not None:
            return self._find(None, precision)
        row = next((c for c in self.profile.configs if c.mode == "onboard"), None)
        if row is None:
            raise ValueError(f"profile {self.profile.name} has no onboard configuration")
        return row

    def encode(
        self, *, seq: int, split: int, precision: str, capture_time: float, send_time: float
    ) -> LocalResult:
        c = self._find(split, precision)
        timings = self.sampler.draw_all(self._rows.components(c, "local"))
        n = self.frames.elements(c)
        data: Any = None
        if self.stamped_frames:
            data = self._template(c, n).stamp(
                seq=seq, capture_time=capture_time, send_time=send_time
            )
        if data is None:
            data = self.frames.encode(
                c, n, vehicle_id=self.vehicle_id, seq=seq, capture_time=capture_time,
                send_time=send_time,
            )  # fmt: skip
        return LocalResult(data, timings, _seconds(timings))

    def _template(self, c: ConfigProfile, n: int) -> FrameTemplate:
        t = self._templates.get((c.key, n))
        if t is None:
            t = self._templates[(c.key, n)] = FrameTemplate(
                self.encoder, self.frames.tensors(c, n), vehicle_id=self.vehicle_id,
                meta=_META, tag_memo=self.tag_memo,
            )  # fmt: skip
        return t

    def onboard(self, *, seq: int, precision: str | None, capture_time: float) -> OnboardResult:
        c = self._onboard_row(precision)
        timings = self.sampler.draw_all(self._rows.components(c, "local", "cpm"))
        n = self.cpms.objects_for(downlink_bytes(c))
        cpm = self.cpms.encode(n, self.vehicle_id, capture_time)
        return OnboardResult(tuple(cpm), n, timings, _seconds(timings))

    def describe(self) -> dict[str, Any]:
        return _describe(self.profile, self.sampler, self.seed)

    def close(self) -> None:
        self.encoder.close()


class EmulatedCloudEngine:
    """The cloud side: verify and decode the frame with ``decoder`` (built with
    :func:`emulated_limits` and the node's keys), draw the configuration's cloud stage times,
    answer with a CPM of its downlink size.

    With ``decode_tensors=False`` (the simulation) the frame is verified and its header parsed and
    checked (:meth:`FrameDecoder.parse`: prefix, HMAC or CRC over the whole frame, header, limits,
    allowed shapes) but its tensor of zeros is not decompressed and dequantized: no model reads
    it, and its time is the drawn one."""

    name = "emulated"

    def __init__(
        self,
        profile: Profile,
        decoder: FrameDecoder,
        *,
        seed: int,
        cpm_max_bytes: int | None = None,
        default_cv: float = DEFAULT_CV,
        decode_tensors: bool = True,
    ) -> None:
        self.profile = profile
        self.decoder = decoder
        self.seed = seed
        self.sampler = StageSampler(np.random.default_rng([seed, 1 << 32]), default_cv)
        self.cpms = CpmSizer(cpm_max_bytes)
        self.decode_tensors = decode_tensors
        self._rows = _Rows(profile)

    def warmup(self) -> None:
        """Size the replies of every enabled configuration, and encode one (the ASN.1 compiler
        loads on first use: a second, which the first frame must not pay)."""
        for c in self.profile.active():
            if c.mode == "hybrid":
                self.cpms.objects_for(downlink_bytes(c))
        self.cpms.encode(1, 1, 1.7e9)

    def process(self, data: bytes, vehicle_id: int) -> CloudResult:
        # Without decode_tensors: prefix, tag (over the whole frame), header and limits.
        decode = self.decoder.decode
        h = decode(data).header if self.decode_tensors else self.decoder.parse(data)[0]
        c = self._rows.find(h.split, h.precision)
        if c is None or c.mode != "hybrid":
            raise CloudFailure(f"no profile configuration split={h.split},{h.precision}")
        timings = self.sampler.draw_all(self._rows.components(c, "cloud"))
        n = self.cpms.objects_for(downlink_bytes(c))
        cpm = self.cpms.encode(n, h.vehicle_id, h.capture_time)
        return CloudResult(h.vehicle_id, h.seq, tuple(cpm), n, timings, _seconds(timings))

    def forget(self, vehicle_id: int) -> None:
        pass  # no state per vehicle

    def describe(self) -> dict[str, Any]:
        return _describe(self.profile, self.sampler, self.seed)

    def close(self) -> None:
        self.decoder.close()
