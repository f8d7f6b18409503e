"""BEVFormer (Li et al., ECCV 2022) in plain torch, splittable after any backbone block.

``build_model(name)`` gives a model in eval mode; see :mod:`common.perception.model.bevformer` for the split
API and :mod:`common.perception.model.features` for what each precision computes in on this CPU.
"""

from __future__ import annotations

from pathlib import Path

from common.perception.model.configs import MODEL_NAMES, ModelConfig, TemporalShift, get_config
from common.perception.model.errors import CheckpointError, FrameMetaError, ModelInputError
from common.perception.model.features import PRECISIONS, SplitFeatures
from common.perception.model.history import BEVHistory
from common.perception.model.inputs import FrameMeta, ModelInputs


def build_model(
    name: str,
    checkpoint: str | Path | None = None,
    *,
    trust_checkpoint: bool = False,
    temporal_shift: str | None = None,
):
    """A BEVFormer of configuration ``name`` ("test", "nano", "tiny", "small", "base").

    Weights are random (seeded, deterministic) unless ``checkpoint`` names an official BEVFormer
    checkpoint of the same configuration; the load report is kept as ``model.load_report``. The
    checkpoint is read with ``torch.load(weights_only=True)``; a file that pickles other objects
    is refused unless ``trust_checkpoint`` (it is then unpickled fully). ``temporal_shift``
    ("2022" or "2023", see :class:`~common.perception.model.configs.TemporalShift`) overrides the
    configuration's: tiny/small/base default to 2022, the behaviour their released checkpoints
    were trained with.
    """
    import torch

    from common.perception.model.bevformer import BEVFormer, load_into

    cfg = get_config(name)
    if temporal_shift is not None:
        cfg = cfg.replace(temporal_shift=TemporalShift.parse(temporal_shift))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = BEVFormer(cfg)
    model.load_report = None
    if checkpoint is not None:
        model.load_report = load_into(model, checkpoint, trust=trust_checkpoint)
    return model.eval()


__all__ = [
    "MODEL_NAMES",
    "PRECISIONS",
    "BEVHistory",
    "CheckpointError",
    "FrameMeta",
    "FrameMetaError",
    "ModelConfig",
    "ModelInputError",
    "ModelInputs",
    "SplitFeatures",
    "TemporalShift",
    "build_model",
    "get_config",
]
