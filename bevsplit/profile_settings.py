"""The options of ``bevsplit profile`` (measuring a profile), as settings: each field is a flag
``--field-name`` and an environment variable (``BEVSPLIT_PROFILE_`` + the field name), generated
by :func:`common.cli.options.node_command`; a description is its help. The profiler's own
settings are :class:`common.profiling.profiler.ProfileSettings`, which the command builds from
these."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.meta import cli
from common.perception.device import DEVICE_HELP


class ProfileCommandSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_PROFILE_", extra="forbid")

    model: str = Field(
        "nano", description="Model configuration: test, micro, nano, tiny, small, base."
    )
    checkpoint: Path | None = Field(None, description="Official BEVFormer checkpoint (.pth).")
    trust_checkpoint: bool = Field(
        False,
        description="Unpickle --checkpoint fully when safe (weights-only) loading refuses it: "
        "trusted files only.",
    )
    splits: str = Field("1-5", description="Splits to profile, e.g. 1-5,8,12.")
    precisions: str = Field("fp32,fp16,fp8", description="Comma-separated precisions.")
    codec: str = Field(
        "zstd",
        description="Lossless codec: zstd (the vehicle's default), zlib (the paper's), lz4, none.",
    )
    level: int | None = Field(None, description="Codec level (default: the codec's).")
    clip: str = Field("10,90", description="Clip percentiles LOW,HIGH, or 'off'.")
    frames: int = Field(5, description="Measured frames per configuration.")
    warmup: int = Field(1, description="Warm-up frames per configuration (not recorded).")
    threads: int = Field(1, description="torch threads.")
    device: str = Field("cpu", description=DEVICE_HELP)
    engine: str = Field(
        "torch", description="Compute engine of the vehicle part: torch, onnx, torch-compiled."
    )
    cloud_engine: str | None = Field(
        None, description="Compute engine of the cloud part (default: --engine's)."
    )
    source: str = Field(
        "world",
        description="Camera frames: world (the default world, rendered once and cached, or "
        "--dataroot), noise, or nuscenes (--dataroot).",
    )
    data: str | None = Field(
        None,
        description="Old name of --source (synthetic = noise).",
        json_schema_extra=cli(hidden=True),
    )
    dataroot: Path | None = Field(
        None, description="Dataroot of --source world (a rendered world) or nuscenes."
    )
    data_split: str | None = Field(
        None,
        description="Scenes of the dataroot (e.g. world_val: the held-out scenes); default all.",
        json_schema_extra=cli(flag="--split"),
    )
    accuracy: str = Field(
        "auto",
        description="proxy (box agreement with the unsplit model), nds (NDS against ground "
        "truth: needs --checkpoint and world or nuscenes frames), or auto (nds when it can).",
    )
    samples: int | None = Field(
        None, description="Frames each configuration's NDS is scored on (default: --frames)."
    )
    bootstrap: int = Field(50, description="Resamples for the NDS's standard error.")
    seed: int = Field(0, description="Seed of the synthetic inputs.")
    datagram_bytes: int = Field(
        1400,
        description="Datagram size the payloads' wire bits assume (the vehicle's --datagram-size).",
    )
    out: Path | None = Field(None, description="Profile JSON to write.")
    name: str | None = Field(None, description="Profile name (default: the file's stem).")
    resume: bool = Field(False, description="Continue an interrupted run (OUT.partial.json).")


class ProfileShowSettings(BaseSettings):
    """``bevsplit profile show PATH``: the options besides the profile."""

    model_config = SettingsConfigDict(env_prefix="BEVSPLIT_PROFILE_SHOW_", extra="forbid")

    plot: Path | None = Field(None, description="Also write a Figure-4-like plot (PNG).")
