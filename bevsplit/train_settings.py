"""The settings of ``bevsplit train`` (pydantic): one field per option; the command's flags and
``BEVSPLIT_TRAIN_*`` variables are generated from them (:mod:`common.cli.options`).

Kept apart from :mod:`bevsplit.train_cli` so that the flags are built without importing torch.
The defaults are ``bevformer_tiny.py``'s where it has one (lr, weight decay, warm-up, cosine
floor, gradient clip), except where training from random initialisation on a CPU differs, as
each help says.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from common.cli.meta import cli

DATA = "Data"
RUN = "Run"
OPTIM = "Optimiser"
REMEDIES = "Convergence"


class TrainSettings(BaseSettings):
    """What ``bevsplit train`` takes."""

    model_config = SettingsConfigDict(
        env_prefix="BEVSPLIT_TRAIN_", extra="forbid", allow_inf_nan=False, frozen=True
    )

    model: str = Field(
        "micro", min_length=1, max_length=40,
        description="Model configuration to train: test, micro (sized for a CPU), nano, tiny, small, base.",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    data: Path = Field(
        description="nuScenes-format dataroot with annotations (the rendered world: "
        "bevsplit world render --out DIR, or nuScenes).",
        json_schema_extra=cli(DATA),
    )
    version: str | None = Field(
        None, max_length=64, description="Table folder under --data (default: the only v1.0-* there).",
        json_schema_extra=cli(DATA),
    )  # fmt: skip
    split: str | None = Field(
        None, max_length=64,
        description="Scenes to train on: a devkit split (mini_train, train, ...) or a custom one "
        "of DATA/VERSION/splits.json (world_train for the rendered world); default: every scene.",
        json_schema_extra=cli(DATA),
    )  # fmt: skip
    out: Path = Field(
        description="Checkpoint to write (mmcv layout, loads with --checkpoint); the loss curve "
        "goes beside it as NAME.curve.csv.",
        json_schema_extra=cli(RUN),
    )
    steps: int = Field(
        1000, ge=1, le=100_000_000, description="Optimisation steps in all (the cosine schedule spans them).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    batch: int = Field(
        1, ge=1, le=256, description="Samples (six-camera frames) per step.",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    seed: int = Field(
        0, ge=0, le=2**31 - 1, description="Seed of the initial weights, the data order, the queue draws, "
        "the augmentation and dropout.", json_schema_extra=cli(RUN),
    )  # fmt: skip
    threads: int | None = Field(
        None, ge=1, le=1024, description="Torch intra-op threads (default: torch's).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    checkpoint_every: int = Field(
        100, ge=1, le=100_000_000, description="Write --out every this many steps (and at the end).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    resume: Path | None = Field(
        None, description="Continue from this training checkpoint, exactly (its settings; "
        "--steps and --checkpoint-every may change).", json_schema_extra=cli(RUN),
    )  # fmt: skip
    log_every_s: float = Field(
        10.0, gt=0, le=86_400, description="Seconds between progress lines when not on a terminal (or CI is set).",
        json_schema_extra=cli(RUN),
    )  # fmt: skip
    lr: float = Field(
        2e-4, gt=0, le=1e30, description="AdamW learning rate (official 2e-4).",
        json_schema_extra=cli(OPTIM),
    )  # fmt: skip
    weight_decay: float = Field(
        0.01, ge=0, le=10, description="AdamW weight decay (official 0.01).",
        json_schema_extra=cli(OPTIM),
    )  # fmt: skip
    backbone_lr_mult: float = Field(
        1.0, ge=0, le=100,
        description="Backbone lr multiplier (official 0.1 is for a pretrained backbone; from random "
        "initialisation 1.0).", json_schema_extra=cli(OPTIM),
    )  # fmt: skip
    warmup_iters: int = Field(
        500, ge=0, le=100_000_000, description="Linear warm-up steps from 1/3 of the lr (official 500).",
        json_schema_extra=cli(OPTIM),
    )  # fmt: skip
    grad_clip: float = Field(
        35.0, gt=0, le=1e9, description="Gradient L2-norm clip (official 35).",
        json_schema_extra=cli(OPTIM),
    )  # fmt: skip
    queue: int = Field(
        1, ge=0, le=16,
        description="Previous frames per sample whose BEVs (no gradient) feed the temporal "
        "attention, drawn from the QUEUE+1 before it (official 2: queue_length 3; each costs about "
        "a third of a step).", json_schema_extra=cli(REMEDIES),
    )  # fmt: skip
    groups: int = Field(
        1, ge=1, le=32,
        description="Group DETR: query groups, each matched one-to-one, self-attention within a "
        "group; inference and the checkpoint keep group 0 (the official layout).",
        json_schema_extra=cli(REMEDIES),
    )  # fmt: skip
    augment: bool = Field(
        True, description="Photometric jitter (brightness, contrast, saturation) of every camera.",
        json_schema_extra=cli(REMEDIES),
    )  # fmt: skip
    grid_mask: bool = Field(
        False, description="BEVFormer's GridMask on the current frame (probability 0.7; official "
        "on; off by default: a regulariser that slows fitting a small world).",
        json_schema_extra=cli(REMEDIES),
    )  # fmt: skip
