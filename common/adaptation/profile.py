"""Profiles: the table optPar works from, as a versioned, validated JSON format.

A profile lists configurations (split, precision). Each configuration carries its accuracy (in the
metric the profile names: NDS, or a named proxy), the payload it sends per frame, and its latency
*components*, each tagged with the stage it belongs to:

- ``local``: on the vehicle before sending (backbone to the split, clipping, compression);
- ``uplink``: a measured vehicle-to-cloud transfer time (informational: the latency model derives
  the upload time from the payload and the bandwidth instead);
- ``cloud``: on the cloud (decompression, the rest of the model, CPM encoding);
- ``downlink``: the measured cloud-to-vehicle time of the reply.

The latency model uses the per-stage sums (:attr:`ConfigProfile.local_ms` and friends); their
spreads are combined as if the components were independent (square root of summed variances).

Built-in profiles live beside this module in ``profiles/NAME.json`` and load by name.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.adaptation.keys import ConfigKey, Precision
from common.inputs import InputFileError, parse_json, read_text

FORMAT = "bevsplit-profile"
VERSION = 1
Stage = Literal["local", "uplink", "cloud", "downlink"]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class ProfileError(ValueError):
    """A profile is malformed; the message names the file and the field."""


class _Strict(BaseModel):
    # allow_inf_nan=False: every number of a profile is finite (JSON's NaN and Infinity included).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Component(_Strict):
    """One measured latency component of a configuration."""

    name: str = Field(min_length=1)
    stage: Stage
    mean_ms: NonNeg
    std_ms: NonNeg | None = None
    median_ms: NonNeg | None = None
    samples: int | None = Field(default=None, ge=1)
    note: str | None = None


class Timing(_Strict):
    mean_ms: NonNeg
    std_ms: NonNeg | None = None


class Source(_Strict):
    """Where the numbers came from."""

    kind: Literal["paper", "measurement"]
    description: str = Field(min_length=1)
    reference: str | None = None
    hardware: str | None = None
    model: str | None = None
    checkpoint: str | None = None
    device: str | None = None
    threads: int | None = None
    codec: str | None = None
    #: The datagram size the payloads assume: ``payload_bits`` are wire bits, the message plus one
    #: fragment header per datagram of this size (:func:`common.wire.fragments.wire_bytes`).
    #: ``None``: not stated (the paper's table).
    datagram_bytes: int | None = Field(default=None, gt=0)
    date: str | None = None


class AccuracyMetric(_Strict):
    """The metric in ``accuracy``: ``NDS``, or ``proxy:<name>`` for anything that is not NDS."""

    name: str
    description: str = ""

    @field_validator("name")
    @classmethod
    def _nds_or_named_proxy(cls, v: str) -> str:
        if v != "NDS" and not (v.startswith("proxy:") and len(v) > len("proxy:")):
            raise ValueError(f"must be 'NDS' or 'proxy:<name>', got {v!r}")
        return v

    @property
    def is_nds(self) -> bool:
        return self.name == "NDS"

    @property
    def label(self) -> str:
        """What to call it in a figure or a table: an NDS that ``bevsplit profile`` measured names
        its frames, as its description begins (``NDS on the bevsplit world (seed 5000)``);
        any other metric is its name (the paper's ``NDS``, ``proxy:box-agreement``)."""
        head = self.description.split(",")[0]
        return head if self.is_nds and head.startswith("NDS on ") else self.name


class ConfigProfile(_Strict):
    """One (split, precision) configuration, or an onboard-only one (no transmission)."""

    mode: Literal["hybrid", "onboard"] = "hybrid"
    split: int | None = Field(default=None, ge=1)
    precision: Precision
    accuracy: float = Field(allow_inf_nan=False)
    payload_bits: NonNeg
    payload_bits_std: NonNeg | None = None
    downlink_payload_bits: NonNeg | None = None
    components: list[Component] = Field(min_length=1)
    measured_e2e: Timing | None = None
    peak_memory_mb: dict[str, NonNeg] | None = None
    fidelity: dict[str, float] | None = None
    enabled: bool = True
    notes: list[str] = Field(default_factory=list)

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, ignored_types=(cached_property,)
    )

    @model_validator(mode="after")
    def _check_mode(self) -> ConfigProfile:
        if self.mode == "hybrid" and self.split is None:
            raise ValueError("a hybrid configuration needs a split")
        if self.mode == "onboard" and (self.split is not None or self.payload_bits != 0):
            raise ValueError("an onboard configuration has no split and no payload")
        names = [c.name for c in self.components]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate component names in {names}")
        return self

    @cached_property
    def key(self) -> ConfigKey:
        """The configuration's identity (made once: the model is frozen); ``str(key)`` is
        ``split=S,fpQ`` or ``onboard,fpQ``, the name used in reports and policies."""
        return ConfigKey(self.split, self.precision)

    def _stage_sum(self, stage: str) -> tuple[float, float | None]:
        comps = [c for c in self.components if c.stage == stage]
        mean = math.fsum(c.mean_ms for c in comps)
        if any(c.std_ms is None for c in comps):
            return mean, None
        return mean, math.sqrt(math.fsum(c.std_ms**2 for c in comps))  # type: ignore[operator]

    @cached_property
    def local_ms(self) -> float:
        return self._stage_sum("local")[0]

    @cached_property
    def cloud_ms(self) -> float:
        return self._stage_sum("cloud")[0]

    @cached_property
    def downlink_ms(self) -> float:
        return self._stage_sum("downlink")[0]

    def stage(self, stage: Stage) -> Timing:
        """Mean and combined spread of one stage."""
        mean, std = self._stage_sum(stage)
        return Timing(mean_ms=mean, std_ms=std)

    def component(self, name: str) -> Component | None:
        return next((c for c in self.components if c.name == name), None)


class Profile(_Strict):
    format: Literal["bevsplit-profile"] = FORMAT
    version: Literal[1] = VERSION
    name: str = Field(min_length=1)
    source: Source
    accuracy_metric: AccuracyMetric
    rate_hz: float = Field(default=10.0, gt=0, allow_inf_nan=False)
    configs: list[ConfigProfile] = Field(min_length=1)
    notes: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique_keys(self) -> Profile:
        seen: set[ConfigKey] = set()
        for i, c in enumerate(self.configs):
            if c.key in seen:
                raise ValueError(f"configs[{i}]: configuration {c.key} appears twice")
            seen.add(c.key)
        if not any(c.enabled for c in self.configs):
            raise ValueError("no configuration is enabled")
        return self

    def active(self) -> list[ConfigProfile]:
        """The enabled configurations, in file order."""
        return [c for c in self.configs if c.enabled]

    def with_enabled(self, modes: Iterable[str]) -> Profile:
        """A copy with every configuration of the given modes enabled."""
        want = set(modes)
        configs = [
            c.model_copy(update={"enabled": True}) if c.mode in want else c for c in self.configs
        ]
        return self.model_copy(update={"configs": configs})

    def to_json(self) -> str:
        return self.model_dump_json(indent=2, exclude_none=True)


# ------------------------------------------------------------------------------------------- I/O


def builtin_names() -> list[str]:
    folder = resources.files("common.adaptation") / "profiles"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def parse_profile(text: str, source: str = "<profile>") -> Profile:
    """Validate profile JSON; errors name ``source``, the field path and what was wrong."""
    try:
        # NaN and Infinity pass here: the model refuses them naming the entry and the field.
        data = parse_json(text, source, allow_nan=True)
    except InputFileError as exc:
        raise ProfileError(str(exc)) from None
    if not isinstance(data, dict):
        raise ProfileError(f"{source}: a profile is a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise ProfileError(f"{source}: format: expected {FORMAT!r}, got {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise ProfileError(
            f"{source}: version: this bevsplit reads version {VERSION}, got {data.get('version')!r}"
        )
    if not data.get("configs"):
        raise ProfileError(f"{source}: configs: the profile has no configurations")
    try:
        return Profile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(f"{source}: {_describe(exc, data)}") from None


def _entry(data: dict, i: int) -> str:
    """``configs[i]`` and, when its fields can be read, the configuration it claims to be."""
    name = f"configs[{i}]"
    entry = data["configs"][i] if isinstance(data.get("configs"), list) else None
    if not isinstance(entry, dict):
        return name
    split, precision = entry.get("split"), entry.get("precision")
    q = precision if isinstance(precision, str) and len(precision) <= 8 else "?"
    if entry.get("mode") == "onboard":
        return f"{name} (onboard,{q})"
    if type(split) is int and -(10**9) < split < 10**9:
        return f"{name} (split={split},{q})"
    return name


def _describe(exc: ValidationError, data: dict) -> str:
    """At most five problems, each ``where: what``; an entry of ``configs`` is named by its index
    and the configuration it claims (``configs[3] (split=999,fp16): split: ...``)."""
    parts = []
    for err in exc.errors()[:5]:
        loc = err["loc"]
        msg = str(err["msg"])
        if err.get("type") == "value_error":
            msg = msg.removeprefix("Value error, ")
        if len(loc) >= 2 and loc[0] == "configs" and isinstance(loc[1], int):
            head, loc = _entry(data, loc[1]), loc[2:]
        else:
            head = ""
        path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")
        where = ": ".join(x for x in (head, path) if x)
        parts.append(f"{where}: {msg}" if where else msg)
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def load_profile(name_or_path: str | Path) -> Profile:
    """A built-in profile by name (``paper``, ...) or a profile JSON file."""
    s = str(name_or_path)
    if not s.endswith(".json") and s in builtin_names():
        ref = resources.files("common.adaptation") / "profiles" / f"{s}.json"
        return parse_profile(ref.read_text(), source=f"builtin:{s}")
    path = Path(s)
    if not path.exists():
        raise ProfileError(
            f"{s}: no such profile file, and not a built-in profile ({', '.join(builtin_names())})"
        )
    try:
        text = read_text(path)  # a regular file only: a FIFO or a device is refused at once
    except InputFileError as exc:
        raise ProfileError(str(exc)) from None
    return parse_profile(text, source=str(path))


def save_profile(profile: Profile, path: str | Path) -> None:
    Path(path).write_text(profile.to_json() + "\n")
