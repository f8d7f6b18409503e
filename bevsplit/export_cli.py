"""``bevsplit export``: the model's vehicle or cloud part as an ONNX file, checked against torch.

``bevsplit export --model nano --split 3 --part vehicle --out nano-v3.onnx`` exports (or takes
from the cache, :mod:`common.compute.export`) the part, copies it to ``--out``, prints its input
and output names and shapes, runs it in ONNX Runtime on the example inputs and prints the largest
difference from torch (the cloud part with a previous BEV). ``--all`` writes every split into the
folder ``--out`` (``<model>-<part>-s<k>.onnx``).
"""

from __future__ import annotations

from pathlib import Path

import typer

from bevsplit.tool_settings import ExportSettings
from common.adaptation.keys import PRECISIONS
from common.cli.errors import fail
from common.cli.options import node_command

#: ``common.compute.parts.PARTS``, not imported here: that module loads torch (tests pin them equal).
PARTS = ("vehicle", "cloud", "backbone")

#: The difference from torch that fails the check (fp32).
CHECK_TOL = 1e-4


@node_command(ExportSettings, "export")
def export(settings: ExportSettings) -> None:
    """Export the vehicle or cloud part to ONNX (cached), print its I/O, check it against torch."""
    s = settings
    model, split, precision, part = s.model, s.split, s.precision, s.part
    out, all_splits, cache_dir, check = s.out, s.all_splits, s.cache_dir, s.check
    from common.perception.model.configs import MODEL_NAMES  # lazy: the package loads torch

    if model not in MODEL_NAMES:
        fail(f"--model {model[:40]!r}: expected one of {', '.join(MODEL_NAMES)}")
    if part not in PARTS:
        fail(f"--part {part[:40]!r}: expected one of {', '.join(PARTS)}")
    if precision not in PRECISIONS:
        fail(f"--precision {precision[:40]!r}: expected one of {', '.join(PRECISIONS)}")
    if all_splits == (split is not None):
        fail("give exactly one of --split K and --all")
    if all_splits and out.exists() and not out.is_dir():
        fail(f"--out {out}: with --all, a folder (a file stands there)")
    if not all_splits and out.is_dir():
        fail(f"--out {out}: is a directory (give a .onnx file, or --all)")
    import torch  # lazy: --help must not load torch

    # lazy: loads torch, which --help need not wait for.
    from common.compute.export import export_part, weights_hash
    from common.compute.onnx_engine import onnxruntime_available
    from common.compute.parts import dense_copy
    from common.perception.model import build_model

    if check and not onnxruntime_available():
        fail("the check needs onnxruntime (pip install -e '.[onnx]'), or give --no-check")
    torch.set_num_threads(1)
    dense = dense_copy(build_model(model))
    n = dense.num_blocks
    splits = range(1, n + 1) if all_splits else [split]
    if any(not 1 <= k <= n for k in splits):
        fail(f"--split {split}: out of range 1..{n} for {model}")
    whash = weights_hash(dense)
    worst = 0.0
    for k in splits:
        dest = out / f"{model}-{part}-s{k}.onnx" if all_splits else out
        res = export_part(dense, k, part, cache_dir=cache_dir, out=dest, whash=whash)
        how = "from the cache" if res.cached else f"exported in {res.seconds:.1f} s"
        typer.echo(f"{dest}: {model} {part} part, split {k} ({precision} on the wire), {how}")
        typer.echo(f"  cache: {res.path}")
        for kind, shapes in (("input ", res.inputs), ("output", res.outputs)):
            for name, shape in shapes.items():
                typer.echo(f"  {kind} {name}: {list(shape)}")
        if check:
            diff = _check(dense, k, part, dest)
            worst = max(worst, diff)
            typer.echo(f"  onnxruntime vs torch: max abs diff {diff:.3g}")
    if check and worst > CHECK_TOL:
        fail(f"onnxruntime differs from torch by {worst:.3g} (> {CHECK_TOL:g})")


def _check(dense, split: int, part: str, path: Path) -> float:
    # lazy: loads torch, which --help need not wait for.
    import torch

    # lazy: loads torch, which --help need not wait for.
    from common.compute.export import example_inputs, part_module
    from common.compute.onnx_engine import session

    example = example_inputs(dense, split, part)
    with torch.inference_mode():
        ref = part_module(dense, split, part)(*example)
    s = session(path)
    feed = {i.name: t.numpy() for i, t in zip(s.get_inputs(), example, strict=True)}
    got = s.run(None, feed)
    return max(float((torch.from_numpy(g) - r).abs().max()) for g, r in zip(got, ref, strict=True))
