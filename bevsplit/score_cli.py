"""``bevsplit score``: a checkpoint's accuracy against a dataroot's ground truth (NDS on the bevsplit
world for a rendered world), unsplit fp32, with its sampling error."""

from __future__ import annotations

import json
import shlex
import sys

import typer

from bevsplit.tool_settings import ScoreSettings
from common.cli.errors import fail
from common.cli.files import check_output
from common.cli.options import node_command


@node_command(ScoreSettings, "score")
def score(settings: ScoreSettings) -> None:
    """NDS, mAP and the TP errors of a model on a dataroot's samples (nuscenes-devkit)."""
    s = settings
    model, checkpoint, data, split, json_out = s.model, s.checkpoint, s.data, s.split, s.json_out
    if json_out is not None:
        check_output(json_out, "--json")
    # Lazy: torch, the model and the devkit load only when something is scored.
    import torch

    # lazy: loads torch, which --help need not wait for.
    from common.datasets.nuscenes import NuScenesSourceError
    from common.datasets.scoring import score_model
    from common.perception.model import build_model
    from common.perception.model.errors import CheckpointError
    from common.world.build import read_world_info

    torch.set_num_threads(s.threads)
    try:
        net = build_model(model, checkpoint=checkpoint) if checkpoint else build_model(model)
        result = score_model(net, data, split=split, max_frames=s.samples, bootstrap=s.bootstrap)
    except (NuScenesSourceError, CheckpointError, FileNotFoundError, ValueError) as exc:
        fail(str(exc).splitlines()[0][:300])
    info = read_world_info(data)
    what = f"NDS on the bevsplit world (seed {info.get('seed')})" if info else "NDS on nuScenes"
    a = result.accuracy
    se = f" +- {result.nds_standard_error:.3f}" if result.nds_standard_error is not None else ""
    errs = ", ".join(f"{k} {v:.3f}" for k, v in a.tp_errors.items())
    typer.echo(
        f"{what}: {a.nds:.3f}{se} (bootstrap s.e.), mAP {a.mean_ap:.3f}, {errs}; "
        f"{result.samples} samples of {data}{' split ' + split if split else ''}, "
        f"{model} {'checkpoint ' + str(checkpoint) if checkpoint else 'random weights'}"
    )
    if json_out is not None:
        doc = {
            "command": shlex.join(["bevsplit", "score", *sys.argv[2:]]),
            "step": _checkpoint_step(checkpoint),
            "metric": what,
            "model": model,
            "checkpoint": checkpoint,
            **result.as_dict(),
        }
        json_out.write_text(json.dumps(doc, indent=2))


def _checkpoint_step(checkpoint: str | None) -> int | None:
    """The training step a checkpoint's ``meta`` records (None: random weights or not recorded)."""
    if checkpoint is None:
        return None
    from common.perception.model.checkpoint import read_checkpoint  # lazy: torch

    obj, _ = read_checkpoint(checkpoint)
    meta = obj.get("meta") if isinstance(obj, dict) else None
    step = meta.get("step") if isinstance(meta, dict) else None
    return int(step) if isinstance(step, int) else None
