"""Training checkpoints: mmcv's layout, so that ``--checkpoint`` loads one like a released one.

The file is ``torch.save`` of ``{"meta": {...}, "state_dict": {...}, "optimizer": {...},
"train_state": {...}}``: ``state_dict`` holds the model's tensors under the official names
(:mod:`common.perception.model.checkpoint`; group-DETR's extra queries are not in it, so it is the
official inference layout), ``meta`` says which configuration, step, seed, command and data made
it, ``optimizer`` is AdamW's state and ``train_state`` the rest a resume needs (step, data
position, the dropout RNG, the extra queries, the training configuration). Everything is plain
tensors, numbers and strings: it loads with ``torch.load(weights_only=True)``.

Writes are atomic: a temporary file in the same folder, then ``os.replace``, so a crash or a
kill mid-write leaves the previous checkpoint whole.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from common.perception.model.checkpoint import TRAINED_FORMAT_PREFIX, read_checkpoint
from common.perception.model.errors import CheckpointError

FORMAT = TRAINED_FORMAT_PREFIX + "1"


def save_atomic(obj: dict[str, Any], path: str | Path) -> Path:
    """``torch.save(obj)`` to a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_training_checkpoint(path: str | Path, config_name: str) -> dict[str, Any]:
    """A training checkpoint of configuration ``config_name`` (safe loading); a checkpoint of
    another configuration, or one without training state, raises one :class:`CheckpointError`."""
    obj, _ = read_checkpoint(path)
    if not isinstance(obj, dict) or not isinstance(obj.get("state_dict"), dict):
        raise CheckpointError(f"{path} holds no state dict: not a BEVFormer checkpoint")
    meta = obj.get("meta") if isinstance(obj.get("meta"), dict) else {}
    name = meta.get("config")
    if name is not None and name != config_name:
        raise CheckpointError(
            f"{path} is a checkpoint of BEVFormer-{str(name)[:40]}, not of {config_name}: "
            f"give --model {str(name)[:40]} or another checkpoint"
        )
    if meta.get("format") != FORMAT or not isinstance(obj.get("train_state"), dict):
        raise CheckpointError(
            f"{path} has no bevsplit training state (optimizer, step, RNG): it can be loaded "
            "for inference (--checkpoint), not resumed"
        )
    return obj
