"""The settings of ``bevsplit world render`` and ``bevsplit world show`` (pydantic); the commands'
flags and ``BEVSPLIT_WORLD_*`` variables are generated from these fields."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.meta import cli
from common.world.build import parse_size

RUN = "World"


class WorldSettings(BaseSettings):
    """What ``bevsplit world render`` takes."""

    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_WORLD_", extra="forbid", allow_inf_nan=False, frozen=True
    )

    out: Path = Field(description="Dataroot to write (nuScenes layout); must not exist unless --force.",
                      json_schema_extra=cli(RUN))  # fmt: skip
    scenes: int = Field(10, ge=1, le=7999, description="Scenes to render (named scene-2001 on).",
                        json_schema_extra=cli(RUN))  # fmt: skip
    samples_per_scene: int = Field(40, ge=2, le=1_000,
                                   description="Key frames per scene (2 Hz, as nuScenes: 40 is 20 s).",
                                   json_schema_extra=cli(RUN))  # fmt: skip
    seed: int = Field(0, ge=0, le=2**31 - 1, description="World seed: the city, scenes and lighting.",
                      json_schema_extra=cli(RUN))  # fmt: skip
    image_size: str = Field("252x448", description="Camera images HxW (nuScenes' 900x1600 scaled; 252x448 is nano's input).",
                            json_schema_extra=cli(RUN))  # fmt: skip
    workers: int = Field(2, ge=1, le=64, description="Worker processes rendering scenes in parallel.",
                         json_schema_extra=cli(RUN))  # fmt: skip
    name: str = Field("world", description="Version name: the tables go to v1.0-<name>.",
                      json_schema_extra=cli(RUN))  # fmt: skip
    force: bool = Field(False, description="Replace --out if it exists (only once the new world is complete).",
                        json_schema_extra=cli(RUN))  # fmt: skip

    @field_validator("image_size")
    @classmethod
    def _size(cls, v: str) -> str:
        parse_size(v)
        return v


class ShowSettings(BaseSettings):
    """What ``bevsplit world show`` takes."""

    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_WORLD_SHOW_", extra="forbid", allow_inf_nan=False, frozen=True
    )

    dataroot: Path = Field(description="A nuScenes dataroot (a rendered world or nuScenes itself).",
                           json_schema_extra=cli(RUN))  # fmt: skip
    sample: int = Field(0, ge=0, description="Sample to draw: its index in scene order.",
                        json_schema_extra=cli(RUN))  # fmt: skip
    out: Path = Field(Path("world-sample.png"), description="PNG to write.",
                      json_schema_extra=cli(RUN))  # fmt: skip
