"""Derive the state-dict layout (key names and shapes) of the released BEVFormer checkpoints.

Independent of bevsplit's model: the numbers come from the upstream configuration files
(``projects/configs/bevformer/bevformer_{tiny,small,base}.py``, executed as the plain Python they
are) and from the constructor defaults of the upstream modules (read from their source with
``ast``: ``PerceptionTransformer``, ``TemporalSelfAttention``, ``MSDeformableAttention3D``,
``CustomMSDeformableAttention``), and the names follow the module hierarchy of the upstream code
and of the mmcv 1.x / mmdet 2.x modules it builds, as read from their sources:

- mmdet ``ResNet``: ``conv1`` (7x7, no bias) + ``bn1`` (``build_norm_layer(..., postfix=1)``;
  mmcv's ``infer_abbr`` names BN/BN2d ``bn``), ``layer{i+1}`` = ``ResLayer`` of ``Bottleneck``\\ s
  (``arch_settings``: 50 -> 3,4,6,3; 101 -> 3,4,23,3; expansion 4; planes ``base_channels*2**i``)
  with ``conv1/bn1, conv2/bn2, conv3/bn3`` and, in block 0, ``downsample.0`` (1x1 conv, no bias)
  + ``downsample.1`` (BN). A DCN stage's ``conv2`` is mmcv's ``ModulatedDeformConv2dPack``:
  ``weight`` (no bias) and ``conv_offset`` = ``Conv2d(in, deform_groups*3*3*3, 3)`` with bias.
  BN holds ``weight, bias, running_mean, running_var, num_batches_tracked`` (torch ``_NormBase``).
- mmdet ``FPN``: ``lateral_convs.i`` (1x1) for every input, ``fpn_convs.i`` (3x3) for every input,
  then ``num_outs - len(in_channels)`` extra ``fpn_convs`` (``add_extra_convs='on_output'``), each a
  mmcv ``ConvModule`` without norm: ``conv.weight`` and ``conv.bias`` (``bias='auto'``).
- ``BEVFormerHead`` (mmdet ``DETRHead``): ``cls_branches.j`` = [Linear, LayerNorm, ReLU] x
  ``num_reg_fcs`` (2) + Linear(num_classes); ``reg_branches.j`` = [Linear, ReLU] x 2 +
  Linear(code_size 10); one per decoder layer (``with_box_refine``); ``bev_embedding``,
  ``query_embedding`` (2 x embed_dims), ``code_weights`` (a Parameter), mmdet's
  ``LearnedPositionalEncoding`` (``row_embed``, ``col_embed``).
- ``PerceptionTransformer.init_layers``: ``level_embeds`` (num_feature_levels, C), ``cams_embeds``
  (num_cams, C), ``reference_points`` = Linear(C, 3), ``can_bus_mlp`` = Sequential(Linear(18,
  C/2), ReLU, Linear(C/2, C), ReLU) + ``norm`` (LayerNorm, ``can_bus_norm=True``).
- mmcv ``BaseTransformerLayer``: ``attentions.i`` in ``operation_order``, ``norms.i`` (LayerNorm)
  per ``'norm'``, ``ffns.0`` = mmcv ``FFN`` (``layers.0.0`` Linear(C, ffn), ``layers.1``
  Linear(ffn, C)); mmcv ``MultiheadAttention`` wraps ``nn.MultiheadAttention`` as ``attn``
  (``in_proj_weight/bias``, ``out_proj``). ``SpatialCrossAttention`` has ``deformable_attention``
  (an ``MSDeformableAttention3D`` without ``output_proj``) and its own ``output_proj``.

Usage (SOURCE is a BEVFormer checkout or a bare git directory of one)::

    python scripts/derive_checkpoint_layout.py SOURCE [--rev HEAD] [--out tests/data/...json]
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import subprocess
import sys
from pathlib import Path

CONFIGS = {
    "tiny": "projects/configs/bevformer/bevformer_tiny.py",
    "small": "projects/configs/bevformer/bevformer_small.py",
    "base": "projects/configs/bevformer/bevformer_base.py",
}
MODULES = "projects/mmdet3d_plugin/bevformer/modules/"
DEFAULTS_OF = {
    "PerceptionTransformer": MODULES + "transformer.py",
    "TemporalSelfAttention": MODULES + "temporal_self_attention.py",
    "MSDeformableAttention3D": MODULES + "spatial_cross_attention.py",
    "CustomMSDeformableAttention": MODULES + "decoder.py",
}
RESNET_BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}  # mmdet ResNet.arch_settings (Bottleneck)
EXPANSION = 4  # mmdet Bottleneck.expansion
CAN_BUS_DIMS = 18  # PerceptionTransformer.init_layers: nn.Linear(18, embed_dims // 2)
CODE_SIZE = 10  # BEVFormerHead: code_size defaults to 10
NUM_REG_FCS = 2  # mmdet DETRHead(num_reg_fcs=2)
OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "bevformer_official_layout.json"


class Source:
    """Files of a BEVFormer checkout, or of one revision of a bare git directory."""

    def __init__(self, root: Path, rev: str) -> None:
        self.root, self.rev = root, rev
        self.bare = not (root / "projects").is_dir()

    def read(self, path: str) -> str:
        if not self.bare:
            return (self.root / path).read_text()
        cmd = ["git", "--git-dir", str(self.root), "show", f"{self.rev}:{path}"]
        return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout

    def commit(self) -> str | None:
        cmd = ["git", "-C", str(self.root), "rev-parse", self.rev]
        if self.bare:
            cmd = ["git", "--git-dir", str(self.root), "rev-parse", self.rev]
        done = subprocess.run(cmd, capture_output=True, text=True)
        return done.stdout.strip() or None if done.returncode == 0 else None


def init_defaults(text: str, cls: str) -> dict:
    """The literal keyword defaults of ``cls.__init__`` in a module's source."""
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ClassDef) and node.name == cls:
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    a = item.args
                    named = a.args[len(a.args) - len(a.defaults) :] + a.kwonlyargs
                    values = list(a.defaults) + list(a.kw_defaults)
                    out = {}
                    for arg, value in zip(named, values, strict=True):
                        if value is None:
                            continue
                        # dict(...) calls and the like are not literals (and not needed here)
                        with contextlib.suppress(ValueError):
                            out[arg.arg] = ast.literal_eval(value)
                    return out
    raise KeyError(f"no class {cls}")


def config_model(text: str) -> dict:
    """The ``model`` dict of an mmcv config file (plain Python: executed, ``_base_`` ignored)."""
    namespace: dict = {}
    exec(compile(text, "<config>", "exec"), namespace)  # upstream config text, dicts only
    return namespace["model"]


class Layout:
    def __init__(self) -> None:
        self.keys: dict[str, list[int]] = {}

    def add(self, name: str, *shape: int) -> None:
        if name in self.keys:
            raise ValueError(f"duplicate key {name}")
        self.keys[name] = list(shape)

    def linear(self, name: str, out: int, cin: int) -> None:
        self.add(name + ".weight", out, cin)
        self.add(name + ".bias", out)

    def bn(self, name: str, c: int) -> None:
        for p in ("weight", "bias", "running_mean", "running_var"):
            self.add(f"{name}.{p}", c)
        self.add(f"{name}.num_batches_tracked")

    def layer_norm(self, name: str, c: int) -> None:
        self.add(name + ".weight", c)
        self.add(name + ".bias", c)

    def conv_module(self, name: str, out: int, cin: int, k: int) -> None:
        self.add(name + ".conv.weight", out, cin, k, k)
        self.add(name + ".conv.bias", out)


def resnet(lay: Layout, p: str, cfg: dict) -> None:
    stem = cfg.get("stem_channels", 64)
    base = cfg.get("base_channels", 64)
    dcn = cfg.get("dcn")
    with_dcn = cfg.get("stage_with_dcn", (False,) * 4)
    lay.add(p + "conv1.weight", stem, 3, 7, 7)
    lay.bn(p + "bn1", stem)
    inplanes = stem
    for i, blocks in enumerate(RESNET_BLOCKS[cfg["depth"]][: cfg.get("num_stages", 4)]):
        planes = base * 2**i
        for j in range(blocks):
            b = f"{p}layer{i + 1}.{j}."
            cin = inplanes if j == 0 else planes * EXPANSION
            lay.add(b + "conv1.weight", planes, cin, 1, 1)
            lay.bn(b + "bn1", planes)
            lay.add(b + "conv2.weight", planes, planes, 3, 3)
            if dcn is not None and with_dcn[i]:
                assert dcn["type"] == "DCNv2", dcn
                offsets = dcn.get("deform_groups", 1) * 3 * 3 * 3
                lay.add(b + "conv2.conv_offset.weight", offsets, planes, 3, 3)
                lay.add(b + "conv2.conv_offset.bias", offsets)
            lay.bn(b + "bn2", planes)
            lay.add(b + "conv3.weight", planes * EXPANSION, planes, 1, 1)
            lay.bn(b + "bn3", planes * EXPANSION)
            if j == 0:  # stride or channel change: every stage's first block of a Bottleneck net
                lay.add(b + "downsample.0.weight", planes * EXPANSION, cin, 1, 1)
                lay.bn(b + "downsample.1", planes * EXPANSION)
        inplanes = planes * EXPANSION


def fpn(lay: Layout, p: str, cfg: dict) -> None:
    ins, out = cfg["in_channels"], cfg["out_channels"]
    start = cfg.get("start_level", 0)
    assert cfg.get("end_level", -1) == -1 and cfg.get("add_extra_convs") == "on_output", cfg
    for i in range(start, len(ins)):
        lay.conv_module(f"{p}lateral_convs.{i - start}", out, ins[i], 1)
    for i in range(start, len(ins)):
        lay.conv_module(f"{p}fpn_convs.{i - start}", out, out, 3)
    extra = cfg["num_outs"] - len(ins) + start
    for i in range(extra):
        lay.conv_module(f"{p}fpn_convs.{len(ins) - start + i}", out, out, 3)


def ffn(lay: Layout, p: str, c: int, hidden: int) -> None:
    lay.linear(p + "layers.0.0", hidden, c)
    lay.linear(p + "layers.1", c, hidden)


def transformer_layer(lay: Layout, p: str, cfg: dict, c: int, defaults: dict) -> None:
    order = cfg["operation_order"]
    attn_cfgs = cfg["attn_cfgs"]
    assert order.count("self_attn") + order.count("cross_attn") == len(attn_cfgs)
    for i, a in enumerate(attn_cfgs):
        ap = f"{p}attentions.{i}."
        kind = a["type"]
        if kind == "TemporalSelfAttention":
            d = {**defaults[kind], **a}
            q, m, lv, pts = d["num_bev_queue"], d["num_heads"], d["num_levels"], d["num_points"]
            lay.linear(ap + "sampling_offsets", q * m * lv * pts * 2, c * q)
            lay.linear(ap + "attention_weights", q * m * lv * pts, c * q)
            lay.linear(ap + "value_proj", c, c)
            lay.linear(ap + "output_proj", c, c)
        elif kind == "SpatialCrossAttention":
            da = a["deformable_attention"]
            d = {**defaults[da["type"]], **da}
            m, lv, pts = d["num_heads"], d["num_levels"], d["num_points"]
            dp = ap + "deformable_attention."
            lay.linear(dp + "sampling_offsets", m * lv * pts * 2, c)
            lay.linear(dp + "attention_weights", m * lv * pts, c)
            lay.linear(dp + "value_proj", c, c)  # MSDeformableAttention3D: output_proj = None
            lay.linear(ap + "output_proj", c, c)
        elif kind == "MultiheadAttention":
            lay.add(ap + "attn.in_proj_weight", 3 * c, c)
            lay.add(ap + "attn.in_proj_bias", 3 * c)
            lay.linear(ap + "attn.out_proj", c, c)
        elif kind == "CustomMSDeformableAttention":
            d = {**defaults[kind], **a}
            m, lv, pts = d["num_heads"], d["num_levels"], d["num_points"]
            lay.linear(ap + "sampling_offsets", m * lv * pts * 2, c)
            lay.linear(ap + "attention_weights", m * lv * pts, c)
            lay.linear(ap + "value_proj", c, c)
            lay.linear(ap + "output_proj", c, c)
        else:
            raise ValueError(f"unknown attention {kind}")
    for i in range(order.count("norm")):
        lay.layer_norm(f"{p}norms.{i}", c)
    for i in range(order.count("ffn")):
        ffn(lay, f"{p}ffns.{i}.", c, cfg["feedforward_channels"])


def head(lay: Layout, p: str, cfg: dict, defaults: dict) -> None:
    tcfg = cfg["transformer"]
    c = tcfg["embed_dims"]
    tdef = {**defaults["PerceptionTransformer"], **tcfg}
    dec = tcfg["decoder"]
    assert cfg["with_box_refine"] and not cfg["as_two_stage"]
    lay.add(p + "code_weights", CODE_SIZE)
    for j in range(dec["num_layers"]):
        b = f"{p}cls_branches.{j}."
        for r in range(NUM_REG_FCS):
            lay.linear(f"{b}{3 * r}", c, c)
            lay.layer_norm(f"{b}{3 * r + 1}", c)
        lay.linear(f"{b}{3 * NUM_REG_FCS}", cfg["num_classes"], c)
    for j in range(dec["num_layers"]):
        b = f"{p}reg_branches.{j}."
        for r in range(NUM_REG_FCS):
            lay.linear(f"{b}{2 * r}", c, c)
        lay.linear(f"{b}{2 * NUM_REG_FCS}", CODE_SIZE, c)
    lay.add(p + "bev_embedding.weight", cfg["bev_h"] * cfg["bev_w"], c)
    lay.add(p + "query_embedding.weight", cfg["num_query"], 2 * c)
    pe = cfg["positional_encoding"]
    assert pe["type"] == "LearnedPositionalEncoding"
    lay.add(p + "positional_encoding.row_embed.weight", pe["row_num_embed"], pe["num_feats"])
    lay.add(p + "positional_encoding.col_embed.weight", pe["col_num_embed"], pe["num_feats"])
    t = p + "transformer."
    lay.add(t + "level_embeds", tdef["num_feature_levels"], c)
    lay.add(t + "cams_embeds", tdef["num_cams"], c)
    lay.linear(t + "reference_points", 3, c)
    lay.linear(t + "can_bus_mlp.0", c // 2, CAN_BUS_DIMS)
    lay.linear(t + "can_bus_mlp.2", c, c // 2)
    if tdef.get("can_bus_norm", True):
        lay.layer_norm(t + "can_bus_mlp.norm", c)
    for part in ("encoder", "decoder"):
        seq = tcfg[part]
        for j in range(seq["num_layers"]):
            transformer_layer(lay, f"{t}{part}.layers.{j}.", seq["transformerlayers"], c, defaults)


def derive(src: Source) -> dict:
    defaults = {cls: init_defaults(src.read(path), cls) for cls, path in DEFAULTS_OF.items()}
    layouts = {}
    for name, path in CONFIGS.items():
        model = config_model(src.read(path))
        lay = Layout()
        resnet(lay, "img_backbone.", model["img_backbone"])
        fpn(lay, "img_neck.", model["img_neck"])
        head(lay, "pts_bbox_head.", model["pts_bbox_head"], defaults)
        layouts[name] = lay.keys
    return {
        "source": {
            "repository": "fundamentalvision/BEVFormer",
            "commit": src.commit(),
            "configs": CONFIGS,
            "module_defaults": {cls: DEFAULTS_OF[cls] for cls in defaults},
            "built_by": "scripts/derive_checkpoint_layout.py (mmcv 1.x / mmdet 2.x hierarchy)",
        },
        "counts": {name: len(keys) for name, keys in layouts.items()},
        "layouts": layouts,
    }


def to_json(data: dict) -> str:
    """JSON with one key of a layout per line (diffs stay readable)."""
    head = {k: v for k, v in data.items() if k != "layouts"}
    lines = [
        "{",
        f' "source": {json.dumps(head["source"])},',
        f' "counts": {json.dumps(head["counts"])},',
    ]
    lines.append(' "layouts": {')
    for i, (name, keys) in enumerate(data["layouts"].items()):
        lines.append(f"  {json.dumps(name)}: {{")
        rows = [f"   {json.dumps(k)}: {json.dumps(v)}" for k, v in keys.items()]
        lines.append(",\n".join(rows))
        lines.append("  }" + ("," if i < len(data["layouts"]) - 1 else ""))
    lines += [" }", "}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path, help="BEVFormer checkout or bare git directory")
    ap.add_argument("--rev", default="HEAD", help="revision of a git directory (default HEAD)")
    ap.add_argument("--out", type=Path, default=OUT, help=f"JSON file to write (default {OUT})")
    args = ap.parse_args(argv)
    data = derive(Source(args.source, args.rev))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(to_json(data))
    print(", ".join(f"{n}: {c} keys" for n, c in data["counts"].items()), "->", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
