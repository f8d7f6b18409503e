"""The training step and the loop: BEVFormer from random initialisation on a :class:`TrainData`.

A step, as upstream's ``BEVFormer.forward_train`` with ``queue_length``:

1. The batch's samples come from a seeded order: epoch ``e`` visits the samples in the permutation
   drawn from ``(seed, e)``; step ``s`` takes positions ``s*B .. s*B+B-1`` of that stream.
2. Per sample, ``queue`` previous frames of its scene are drawn at random from the ``queue + 1``
   before it (upstream's ``queue_length = 3`` draws 2 of the 3 before; fewer at a scene's start)
   and kept in time order; their BEVs are computed without gradient with the model in eval mode
   (upstream's ``obtain_history_bev``), each on the one before it, into a :class:`BEVHistory`
   that gives the current frame its previous BEV and CAN-bus deltas as inference does.
3. The current frames run :meth:`BEVFormer.forward_train` (train mode, dropout on; BatchNorm is
   unfrozen and learns, statistics and affine parameters, as it must from random initialisation:
   upstream's tiny freezes it, ``norm_eval=True``, because it starts from ImageNet weights;
   nothing else is frozen either, upstream's ``frozen_stages=1`` included), every decoder layer is
   matched and weighed (:func:`~common.perception.training.losses.detection_loss`), the total is
   back-propagated, gradients clipped to norm 35, and AdamW steps at the schedule's lr.
4. A NaN or infinite loss, matching cost or gradient norm stops before the weights change
   (:class:`NonFiniteError`); :func:`train` turns it into :class:`TrainingStopped` naming the step
   and the last good checkpoint.

Group DETR (``groups`` G > 1) trains G groups of ``num_query`` queries, group 0 being the model's
own ``query_embedding`` and groups 1..G-1 extra embeddings held by the trainer; inference and the
saved ``state_dict`` use group 0 only (the official layout).

Everything random is seeded: the model's initialisation and the extra queries from ``seed``; the
data order, the queue draws and the augmentation from ``(seed, step)``; dropout from a torch RNG
state owned by the trainer (the process' global RNG is left as it was). A resume restores the
weights, AdamW's state, the step and that RNG state, so it continues exactly.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.perception.model.bevformer import BEVFormer
from common.perception.model.configs import ModelConfig, get_config
from common.perception.model.history import BEVHistory
from common.perception.model.inputs import ModelInputs
from common.perception.training.assigner import HungarianAssigner3D, NonFiniteError
from common.perception.training.augment import grid_mask, photometric_jitter
from common.perception.training.checkpoint import FORMAT, save_atomic
from common.perception.training.data import TrainData, TrainSample
from common.perception.training.losses import detection_loss, loss_names
from common.perception.training.schedule import (
    GRAD_CLIP,
    LR,
    MIN_LR_RATIO,
    WARMUP_ITERS,
    WARMUP_RATIO,
    WEIGHT_DECAY,
    Schedule,
    build_optimizer,
    set_lr,
)

# Stream tags of the seeded numpy generators, so that no two uses share draws.
_ORDER, _STEP = 0, 1


@dataclass(frozen=True)
class TrainConfig:
    """How a run trains (the defaults are ``bevformer_tiny.py``'s where it has them)."""

    steps: int = 1000
    batch: int = 1
    lr: float = LR
    weight_decay: float = WEIGHT_DECAY
    backbone_lr_mult: float = 1.0  # upstream 0.1 is for a pretrained backbone
    warmup_iters: int = WARMUP_ITERS
    warmup_ratio: float = WARMUP_RATIO
    min_lr_ratio: float = MIN_LR_RATIO
    grad_clip: float = GRAD_CLIP
    seed: int = 0
    groups: int = 1
    queue: int = 1  # previous frames per sample (upstream: 2, its queue_length 3 minus the current)
    augment: bool = True
    grid_mask: bool = False  # upstream True; off by default here (see augment.grid_mask)
    checkpoint_every: int = 100

    #: What a resume may change; every other field is the checkpoint's.
    RESUMABLE = ("steps", "checkpoint_every")

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "groups", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.queue < 0 or self.warmup_iters < 0:
            raise ValueError("queue and warmup_iters must not be negative")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr}")

    def schedule(self) -> Schedule:
        return Schedule(self.lr, self.steps, self.warmup_iters, self.warmup_ratio,
                        self.min_lr_ratio)  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class StepRecord:
    """One finished step: ``step`` counts the steps done (1 after the first)."""

    step: int
    loss: float
    parts: dict[str, float]
    lr: float
    grad_norm: float
    wall_s: float  # training time so far, resumed runs' included
    samples: tuple[int, ...] = ()


class TrainingStopped(RuntimeError):
    """Training stopped at ``step`` because ``what`` was not finite; ``checkpoint`` (or None)
    holds the last good state, of step ``checkpoint_step``."""

    def __init__(self, step: int, what: str, checkpoint: Path | None, checkpoint_step: int | None):
        kept = (
            f"the last good checkpoint is {checkpoint} (step {checkpoint_step})"
            if checkpoint is not None
            else "no checkpoint was written before it"
        )
        super().__init__(f"{what} is not finite at step {step}; training stopped, {kept}")
        self.step, self.what = step, what
        self.checkpoint, self.checkpoint_step = checkpoint, checkpoint_step


def init_model(config: ModelConfig | str, seed: int = 0) -> BEVFormer:
    """A randomly initialised BEVFormer seeded by ``seed`` (the global RNG is left as it was)."""
    cfg = get_config(config) if isinstance(config, str) else config
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return BEVFormer(cfg)


def _extra_queries(cfg: ModelConfig, groups: int, seed: int) -> nn.Parameter | None:
    """Query embeddings of groups 1..G-1, drawn as ``nn.Embedding`` draws (standard normal)."""
    if groups == 1:
        return None
    gen = torch.Generator().manual_seed(seed + 1)
    return nn.Parameter(torch.randn((groups - 1) * cfg.num_query, 2 * cfg.embed_dims,
                                    generator=gen))  # fmt: skip


def _seeded_rng_state(seed: int) -> torch.Tensor:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return torch.get_rng_state()


def batch_inputs(samples: list[TrainSample]) -> ModelInputs:
    """Unbatched samples -> one batched :class:`ModelInputs` (B, 6, 3, H, W)."""
    images = torch.stack([s.inputs.images for s in samples])
    return ModelInputs(images=images, meta=[s.inputs.meta for s in samples])


@dataclass(eq=False)
class Trainer:
    """One training run's state and its step (see the module doc)."""

    model: BEVFormer
    data: TrainData
    config: TrainConfig
    step: int = 0
    wall_s: float = 0.0
    extra_queries: nn.Parameter | None = field(init=False, default=None)
    rng_state: torch.Tensor = field(init=False)
    optimizer: torch.optim.Optimizer = field(init=False)
    assigner: HungarianAssigner3D = field(default_factory=HungarianAssigner3D)

    def __post_init__(self) -> None:
        c = self.config
        if len(self.data) < 1:
            raise ValueError("no training samples")
        self.model.img_backbone.unfreeze_norms()  # from random initialisation BN must learn
        self.extra_queries = _extra_queries(self.model.config, c.groups, c.seed)
        self.rng_state = _seeded_rng_state(c.seed)
        extra = [] if self.extra_queries is None else [self.extra_queries]
        self.optimizer = build_optimizer(
            self.model, extra, lr=c.lr, weight_decay=c.weight_decay,
            backbone_lr_mult=c.backbone_lr_mult,
        )  # fmt: skip
        self._perms: dict[int, np.ndarray] = {}

    # ----------------------------------------------------------------------------------- data
    def indices(self, step: int) -> list[int]:
        """The samples of step ``step`` (0-based)."""
        n, b = len(self.data), self.config.batch
        out = []
        for pos in range(step * b, (step + 1) * b):
            epoch = pos // n
            if epoch not in self._perms:
                rng = np.random.default_rng([self.config.seed, _ORDER, epoch])
                self._perms = {epoch: rng.permutation(n)}
            out.append(int(self._perms[epoch][pos % n]))
        return out

    def queue_of(self, i: int, rng: np.random.Generator) -> list[int]:
        """The previous frames sample ``i`` trains with, in time order."""
        k = self.config.queue
        if k == 0:
            return []
        scene, index = self.data.position(i)
        before = [i - d for d in range(1, min(k + 1, index) + 1)]
        before = [j for j in before if self.data.position(j)[0] == scene]
        if len(before) <= k:
            return sorted(before)
        return sorted(int(j) for j in rng.choice(before, size=k, replace=False))

    def _load(self, i: int, rng: np.random.Generator) -> TrainSample:
        s = self.data.sample(i)
        if not self.config.augment:
            return s
        cfg = self.model.config
        images = photometric_jitter(s.inputs.images, cfg.img_norm, cfg.original_size, rng)
        return replace(s, inputs=ModelInputs(images=images, meta=s.inputs.meta))

    def _history(self, queue: list[int], rng: np.random.Generator) -> BEVHistory:
        """The previous frames' BEVs, one on the other, without gradient, in eval mode. As
        upstream's ``union2one``, only a change of scene drops the previous BEV (no time-gap
        limit: the queue may skip frames)."""
        history = BEVHistory(max_gap_s=math.inf)
        if not queue:
            return history
        self.model.eval()
        try:
            for j in queue:
                self.model.encode_into(self._load(j, rng).inputs, history)
        finally:
            self.model.train()
        return history

    # ----------------------------------------------------------------------------------- step
    def train_step(self) -> StepRecord:
        """One optimisation step (see the module doc); raises :class:`NonFiniteError` before
        changing any weight if the loss, the matching cost or the gradient norm is not finite."""
        t0 = time.perf_counter()
        ids = self.indices(self.step)
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.rng_state)
            record = self._step(ids)
            self.rng_state = torch.get_rng_state()
        self.wall_s += time.perf_counter() - t0
        self.step += 1
        return replace(record, step=self.step, wall_s=self.wall_s)

    def forward_loss(self, ids: list[int], step: int) -> dict[str, torch.Tensor]:
        """The loss parts of samples ``ids`` with step ``step``'s queue draws and augmentation,
        in train mode (dropout from the torch RNG as it stands)."""
        c = self.config
        self.model.train()
        samples, histories = [], []
        for j, i in enumerate(ids):
            rng = np.random.default_rng([c.seed, _STEP, step, j])
            histories.append(self._history(self.queue_of(i, rng), rng))
            sample = self._load(i, rng)
            if c.grid_mask:
                masked = grid_mask(sample.inputs.images, rng)
                sample = replace(sample, inputs=ModelInputs(masked, sample.inputs.meta))
            samples.append(sample)
        _, cls, boxes = self.model.forward_train(
            batch_inputs(samples), histories, extra_queries=self.extra_queries, groups=c.groups
        )
        return detection_loss(cls, boxes, [s.targets for s in samples], c.groups,
                              self.assigner, self.model.pts_bbox_head.code_weights)  # fmt: skip

    def batch_loss(self, ids: list[int], step: int, rng_state: torch.Tensor) -> float:
        """:meth:`forward_loss`'s total without gradient, with dropout drawn from ``rng_state``
        (the trainer's own RNG is not touched): a step's loss measured again."""
        buffers = self._buffers()
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.set_rng_state(rng_state)
            loss = float(sum(self.forward_loss(ids, step).values()))
        self._restore(buffers)  # BatchNorm's statistics as they were
        return loss

    def _buffers(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.model.named_buffers()}

    def _restore(self, buffers: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            for k, v in self.model.named_buffers():
                v.copy_(buffers[k])

    def _step(self, ids: list[int]) -> StepRecord:
        c = self.config
        buffers = self._buffers()
        try:
            parts = self.forward_loss(ids, self.step)
            loss = sum(parts.values())
            if not torch.isfinite(loss):
                raise NonFiniteError(f"the loss ({float(loss.detach())})")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, c.grad_clip))
            if not math.isfinite(grad_norm):
                raise NonFiniteError(f"the gradient norm ({grad_norm})")
        except NonFiniteError:
            self._restore(buffers)  # BatchNorm's statistics back to the last good step's
            raise
        lr = c.schedule().lr(self.step)
        set_lr(self.optimizer, lr)
        self.optimizer.step()
        return StepRecord(
            step=self.step, loss=float(loss.detach()),
            parts={k: float(v.detach()) for k, v in parts.items()},
            lr=lr, grad_norm=grad_norm, wall_s=0.0, samples=tuple(ids),
        )  # fmt: skip

    # ----------------------------------------------------------------------------- checkpoints
    def checkpoint(self, meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """The mmcv-style checkpoint object (:mod:`common.perception.training.checkpoint`)."""
        info = {
            "format": FORMAT,
            "config": self.model.config.name,
            "step": self.step,
            "seed": self.config.seed,
            "train": self.config.as_dict(),
            "data": self.data.describe(),
            "torch": str(torch.__version__),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **(meta or {}),
        }
        state = {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
        return {
            "meta": info,
            "state_dict": state,
            "optimizer": self.optimizer.state_dict(),
            "train_state": {
                "step": self.step,
                "position": self.step * self.config.batch,
                "wall_s": self.wall_s,
                "rng": self.rng_state.clone(),
                "extra_queries": None
                if self.extra_queries is None
                else self.extra_queries.detach().clone(),
            },
        }

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
        return save_atomic(self.checkpoint(meta), path)

    @classmethod
    def resume(cls, model: BEVFormer, data: TrainData, obj: dict[str, Any],
               **changes: Any) -> Trainer:  # fmt: skip
        """The trainer of a checkpoint (from :func:`read_training_checkpoint`), with only the
        :attr:`TrainConfig.RESUMABLE` fields changed."""
        bad = sorted(set(changes) - set(TrainConfig.RESUMABLE))
        if bad:
            raise ValueError(f"a resume keeps the checkpoint's {', '.join(bad)}")
        config = replace(TrainConfig.from_dict(obj["meta"]["train"]), **changes)
        ts = obj["train_state"]
        if int(ts["step"]) > config.steps:
            raise ValueError(
                f"the checkpoint is at step {ts['step']}, past the {config.steps} steps asked"
            )
        model.load_state_dict(obj["state_dict"])
        trainer = cls(model, data, config)
        if trainer.extra_queries is not None:
            with torch.no_grad():
                trainer.extra_queries.copy_(ts["extra_queries"])
        trainer.optimizer.load_state_dict(obj["optimizer"])
        trainer.step, trainer.wall_s = int(ts["step"]), float(ts["wall_s"])
        trainer.rng_state = ts["rng"].clone()
        return trainer


# ------------------------------------------------------------------------------------ the curve


def curve_path(checkpoint: str | Path) -> Path:
    """The loss curve beside a checkpoint: ``run.pth`` -> ``run.curve.csv``."""
    p = Path(checkpoint)
    return p.with_name(p.stem + ".curve.csv")


class Curve:
    """``step, loss, <parts>, lr, grad_norm, wall_s`` rows, one per step, flushed as written; a
    resume keeps the rows up to its step and continues the file."""

    def __init__(self, path: Path, parts: list[str], start_step: int) -> None:
        self.path = path
        self.columns = ["step", "loss", *parts, "lr", "grad_norm", "wall_s"]
        kept: list[list[str]] = []
        if start_step > 0 and path.is_file():
            with path.open(newline="") as f:
                rows = list(csv.reader(f))
            if rows and rows[0] == self.columns:
                kept = [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= start_step]
        self._file = path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(self.columns)
        self._writer.writerows(kept)
        self._file.flush()

    def append(self, r: StepRecord) -> None:
        parts = [f"{r.parts.get(c, float('nan')):.6g}" for c in self.columns[2:-3]]
        self._writer.writerow([r.step, f"{r.loss:.6g}", *parts, f"{r.lr:.6g}",
                               f"{r.grad_norm:.6g}", f"{r.wall_s:.3f}"])  # fmt: skip
        self._file.flush()

    def close(self) -> None:
        self._file.close()


# ------------------------------------------------------------------------------------- the loop


def train(
    trainer: Trainer,
    out: str | Path,
    *,
    meta: dict[str, Any] | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
    until: int | None = None,
    resumed_from: str | Path | None = None,
) -> Trainer:
    """Run ``trainer`` to ``config.steps`` (or stop after step ``until``), writing the checkpoint
    ``out`` every ``checkpoint_every`` steps and at the end, and the curve beside it. A
    non-finite value raises :class:`TrainingStopped` naming the last good checkpoint (``out``,
    or ``resumed_from`` when none was written since)."""
    out = Path(out)
    c = trainer.config
    stop = c.steps if until is None else min(c.steps, until)
    layers = trainer.model.config.decoder_layers
    curve = Curve(curve_path(out), loss_names(layers), trainer.step)
    saved = trainer.step if trainer.step > 0 else None
    saved_at = Path(resumed_from) if resumed_from is not None and saved is not None else None
    try:
        while trainer.step < stop:
            try:
                record = trainer.train_step()
            except NonFiniteError as exc:
                raise TrainingStopped(trainer.step + 1, exc.what, saved_at, saved) from None
            curve.append(record)
            if record.step % c.checkpoint_every == 0 or record.step == stop:
                trainer.save(out, meta)
                saved, saved_at = record.step, out
            if on_step is not None:
                on_step(record)
    finally:
        curve.close()
    return trainer
