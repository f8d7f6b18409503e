"""``bevsplit train``: train a BEVFormer checkpoint on a nuScenes-format dataroot (the rendered
world, or nuScenes) with :mod:`common.perception.training`."""

from __future__ import annotations

import shlex
import sys
import time

from bevsplit.console import make_console
from bevsplit.train_settings import TrainSettings
from common.cli.errors import fail
from common.cli.files import check_output
from common.cli.options import node_command


def _plain_line(step: int, total: int, loss: float, rate: float, eta_s: float) -> str:
    eta = f"{eta_s / 60:.1f} min" if eta_s >= 60 else f"{eta_s:.0f} s"
    return f"step {step}/{total} loss {loss:.4f} {rate:.2f} steps/s eta {eta}"


class TrainProgress:
    """A rich progress bar (loss, steps/s, ETA) on a terminal; otherwise, or with ``CI`` set, a
    plain line every ``every_s`` seconds and at the last step."""

    def __init__(self, console, start: int, total: int, every_s: float) -> None:
        # lazy: the progress modules (rich's live display, 5 ms), which --help need not wait for
        from common.reports.progress import live_output

        self.start, self.total, self.every_s = start, total, every_s
        self.t0 = time.perf_counter()
        self._last_plain: float | None = None
        self.console = console
        self.bar = None
        if live_output(console.file) and console.is_terminal:
            from rich.progress import (  # lazy: as live_output above
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("training"), BarColumn(), MofNCompleteColumn(),
                TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} steps/s"),
                TimeRemainingColumn(), console=console,
            )  # fmt: skip
            self.task = self.bar.add_task("train", total=total, completed=start, loss="-", rate="-")
            self.bar.start()

    def __call__(self, record) -> None:
        now = time.perf_counter()
        done = record.step - self.start
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - record.step) / max(rate, 1e-9)
        if self.bar is not None:
            self.bar.update(
                self.task, completed=record.step, loss=f"{record.loss:.4f}", rate=f"{rate:.2f}"
            )
            return
        if (
            self._last_plain is None
            or now - self._last_plain >= self.every_s
            or record.step == self.total
        ):
            self._last_plain = now
            line = _plain_line(record.step, self.total, record.loss, rate, eta)
            self.console.print(line, markup=False, highlight=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _load_data(s: TrainSettings, config):
    """The training samples of --data (one line and exit 2 for anything that cannot train)."""
    # lazy: the dataset's modules import torch, which --help need not wait for
    from common.datasets.nds import NuScenesDevkitMissing
    from common.datasets.nuscenes import NuScenesSource, NuScenesSourceError
    from common.datasets.targets import NuScenesTrainData

    try:
        source = NuScenesSource(s.data, s.version, config, split=s.split)
        data = NuScenesTrainData(source)
        boxes = data.count_boxes()
    except NuScenesDevkitMissing as exc:
        fail(str(exc))
    except NuScenesSourceError as exc:
        fail(f"--data {s.data}: {exc}")
    except (ValueError, OSError, KeyError, AssertionError) as exc:
        # The devkit raises these for missing or incomplete tables.
        fail(f"--data {s.data}: not a readable nuScenes dataroot ({type(exc).__name__}: "
             f"{str(exc)[:300]})")  # fmt: skip
    if boxes == 0:
        fail(
            f"--data {s.data}: no ground-truth box of the ten detection classes with points "
            "inside the point-cloud range in the selected samples: nothing to train on"
        )
    return data, boxes


@node_command(TrainSettings, "train")
def train(settings: TrainSettings) -> None:
    """Train a BEVFormer checkpoint on a nuScenes-format dataroot (for instance the rendered
    world: --data DIR --split world_train), from random initialisation, as BEVFormer trains
    (Hungarian matching, focal + L1 losses on every decoder layer, AdamW with warm-up and cosine
    schedule, a temporal queue), writing an mmcv-style checkpoint that --checkpoint loads.

    Every option is also an environment variable, named in its help (BEVSPLIT_TRAIN_ + the field
    name); flags win."""
    # Lazy: torch and the devkit, which --help need not wait for.
    import torch

    from common.perception.model.configs import get_config
    from common.perception.model.errors import CheckpointError
    from common.perception.training.checkpoint import read_training_checkpoint
    from common.perception.training.loop import (
        Trainer,
        TrainingStopped,
        curve_path,
        init_model,
    )
    from common.perception.training.loop import train as run_training

    s = settings
    try:
        config = get_config(s.model)
    except ValueError as exc:
        fail(f"--model: {exc}")
    check_output(s.out, "--out")
    if s.threads is not None:
        torch.set_num_threads(s.threads)
    saved = None
    if s.resume is not None:
        try:
            saved = read_training_checkpoint(s.resume, config.name)
        except CheckpointError as exc:
            fail(f"--resume: {exc}")
    data, boxes = _load_data(s, config)
    model = init_model(config, s.seed)
    try:
        if saved is None:
            trainer = Trainer(model, data, _train_config(s))
        else:
            # A resume keeps the checkpoint's --steps and --checkpoint-every unless given again.
            given = {
                k: getattr(s, k) for k in ("steps", "checkpoint_every") if k in s.model_fields_set
            }
            trainer = Trainer.resume(model, data, saved, **given)
    except (ValueError, RuntimeError, KeyError) as exc:
        where = "the settings" if s.resume is None else f"--resume {s.resume}"
        fail(f"{where}: {str(exc)[:300]}")
    console = make_console()
    c = trainer.config
    console.print(
        f"training BEVFormer-{config.name} on {len(data)} samples ({boxes} boxes) of {s.data}: "
        f"steps {trainer.step}->{c.steps}, batch {c.batch}, queue {c.queue}, groups {c.groups}, "
        f"lr {c.lr:g}, seed {c.seed}, {torch.get_num_threads()} threads",
        markup=False, highlight=False,
    )  # fmt: skip
    meta = {
        "command": shlex.join(["bevsplit", "train", *sys.argv[2:]]),
        "split": s.split,
        "resumed_from": None if s.resume is None else str(s.resume),
    }
    progress = TrainProgress(console, trainer.step, c.steps, s.log_every_s)
    try:
        run_training(trainer, s.out, meta=meta, on_step=progress, resumed_from=s.resume)
    except TrainingStopped as exc:
        progress.close()
        fail(str(exc))
    except KeyboardInterrupt:
        progress.close()
        fail(f"interrupted at step {trainer.step}; continue with --resume {s.out}", code=130)
    progress.close()
    console.print(
        f"wrote {s.out} (step {trainer.step}) and {curve_path(s.out)}; "
        f"load it with --model {config.name} --checkpoint {s.out}",
        markup=False, highlight=False,
    )  # fmt: skip


def _train_config(s: TrainSettings):
    from common.perception.training.loop import TrainConfig  # lazy: torch, as in train()

    return TrainConfig(
        steps=s.steps, batch=s.batch, lr=s.lr, weight_decay=s.weight_decay,
        backbone_lr_mult=s.backbone_lr_mult, warmup_iters=s.warmup_iters, grad_clip=s.grad_clip,
        seed=s.seed, groups=s.groups, queue=s.queue, augment=s.augment, grid_mask=s.grid_mask,
        checkpoint_every=s.checkpoint_every,
    )  # fmt: skip
