"""Milliseconds per training step of BEVFormer configurations on this machine's CPU.

A step is what ``bevsplit train`` runs: the queue's previous BEVs (no gradient), forward with
autograd, the matching and the loss of every decoder layer, backward, gradient clipping and AdamW,
on one six-camera sample (``--batch``) of random images with a few boxes (no disk reads: the
images are made in memory at the configuration's input size). The first ``--warmup`` steps are
not timed.

Usage::

    OMP_NUM_THREADS=2 PYTHONPATH=$PWD python scripts/train_step_ms.py --threads 2 test micro nano
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

from common.perception.model.inputs import ModelInputs, synthetic_meta
from common.perception.training.data import GroundTruth, InMemoryData, TrainSample
from common.perception.training.loop import TrainConfig, Trainer, init_model


def synthetic_data(cfg, frames: int, seed: int = 0) -> InMemoryData:
    """One scene of ``frames`` frames 0.5 s apart, random images, six boxes each."""
    rng = np.random.default_rng(seed)
    samples = []
    for k in range(frames):
        meta = synthetic_meta(rng, cfg.image_size, cfg.original_size, cfg.num_cams, "scene-0",
                              timestamp=0.5 * k)  # fmt: skip
        images = torch.from_numpy(
            rng.standard_normal((cfg.num_cams, 3, *cfg.image_size), dtype=np.float32)
        )
        boxes = np.zeros((6, 9))
        boxes[:, 0:2] = rng.uniform(-40, 40, (6, 2))
        boxes[:, 3:6] = rng.uniform(0.5, 5.0, (6, 3))
        boxes[:, 6] = rng.uniform(-math.pi, math.pi, 6)
        targets = GroundTruth(boxes, rng.integers(0, 10, 6))
        samples.append(TrainSample(ModelInputs(images, meta), targets, "scene-0", k))
    return InMemoryData(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("configs", nargs="*", default=["test", "micro", "nano"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--queue", default="0,1", help="queue lengths to time, comma-separated")
    parser.add_argument("--groups", type=int, default=1)
    args = parser.parse_args()
    queues = [int(q) for q in args.queue.split(",")]
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, "
          f"groups {args.groups}")  # fmt: skip
    for name in args.configs:
        model = init_model(name, 0)
        data = synthetic_data(model.config, max(4, max(queues) + 2))
        for queue in queues:
            cfg = TrainConfig(steps=args.steps + args.warmup, batch=args.batch, queue=queue,
                              groups=args.groups, augment=True)  # fmt: skip
            trainer = Trainer(init_model(name, 0), data, cfg)
            times = []
            for i in range(cfg.steps):
                t0 = time.perf_counter()
                trainer.train_step()
                if i >= args.warmup:
                    times.append((time.perf_counter() - t0) * 1e3)
            print(f"{name:6s} queue {queue}: median {statistics.median(times):7.1f} ms/step "
                  f"(min {min(times):.1f}, max {max(times):.1f}, {len(times)} steps)")  # fmt: skip


if __name__ == "__main__":
    main()
