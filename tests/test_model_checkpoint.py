"""Checkpoint key map against key names and shapes written down from the official BEVFormer source
(mmdet ResNet + DCNv2, mmdet FPN, projects/mmdet3d_plugin/bevformer/*), and loading.

``tests/data/bevformer_official_layout.json`` is written by ``scripts/derive_checkpoint_layout.py``
from the upstream configs and module sources (not from this project's model)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cloud.settings import CloudSettings
from common.perception.model import CheckpointError, build_model
from common.perception.model.bevformer import BEVFormer
from common.perception.model.checkpoint import (
    compare,
    guess_config,
    load_checkpoint,
    map_key,
    official_key_shapes,
    read_checkpoint,
)
from common.perception.model.configs import CONFIGS, TemporalShift
from vehicle.settings import VehicleSettings

# Written by hand from the official module hierarchy for bevformer_base.py (R101-DCN, 4-level FPN,
# BEV 200x200, 6+6 layers, 8 heads, 8 SCA points over 4 levels, 4 TSA/decoder points).
BASE_KEYS = {
    "img_backbone.conv1.weight": (64, 3, 7, 7),
    "img_backbone.bn1.running_var": (64,),
    "img_backbone.layer1.0.downsample.0.weight": (256, 64, 1, 1),
    "img_backbone.layer1.2.conv3.weight": (256, 64, 1, 1),
    "img_backbone.layer2.0.conv1.weight": (128, 256, 1, 1),
    "img_backbone.layer2.3.conv2.weight": (128, 128, 3, 3),
    "img_backbone.layer3.0.conv2.conv_offset.weight": (27, 256, 3, 3),
    "img_backbone.layer3.22.conv2.weight": (256, 256, 3, 3),
    "img_backbone.layer3.22.conv2.conv_offset.bias": (27,),
    "img_backbone.layer4.0.downsample.0.weight": (2048, 1024, 1, 1),
    "img_backbone.layer4.2.bn3.num_batches_tracked": (),
    "img_neck.lateral_convs.0.conv.weight": (256, 512, 1, 1),
    "img_neck.lateral_convs.2.conv.weight": (256, 2048, 1, 1),
    "img_neck.fpn_convs.3.conv.weight": (256, 256, 3, 3),
    "img_neck.fpn_convs.3.conv.bias": (256,),
    "pts_bbox_head.code_weights": (10,),
    "pts_bbox_head.bev_embedding.weight": (40000, 256),
    "pts_bbox_head.query_embedding.weight": (900, 512),
    "pts_bbox_head.positional_encoding.row_embed.weight": (200, 128),
    "pts_bbox_head.positional_encoding.col_embed.weight": (200, 128),
    "pts_bbox_head.cls_branches.0.1.weight": (256,),
    "pts_bbox_head.cls_branches.5.6.weight": (10, 256),
    "pts_bbox_head.reg_branches.5.2.weight": (256, 256),
    "pts_bbox_head.reg_branches.5.4.bias": (10,),
    "pts_bbox_head.transformer.level_embeds": (4, 256),
    "pts_bbox_head.transformer.cams_embeds": (6, 256),
    "pts_bbox_head.transformer.reference_points.weight": (3, 256),
    "pts_bbox_head.transformer.can_bus_mlp.0.weight": (128, 18),
    "pts_bbox_head.transformer.can_bus_mlp.2.weight": (256, 128),
    "pts_bbox_head.transformer.can_bus_mlp.norm.bias": (256,),
    "pts_bbox_head.transformer.encoder.layers.5.attentions.0.sampling_offsets.weight": (128, 512),
    "pts_bbox_head.transformer.encoder.layers.5.attentions.0.attention_weights.weight": (64, 512),
    "pts_bbox_head.transformer.encoder.layers.0.attentions.0.value_proj.weight": (256, 256),
    "pts_bbox_head.transformer.encoder.layers.0.attentions.1.deformable_attention"
    ".sampling_offsets.weight": (512, 256),
    "pts_bbox_head.transformer.encoder.layers.0.attentions.1.deformable_attention"
    ".attention_weights.bias": (256,),
    "pts_bbox_head.transformer.encoder.layers.0.attentions.1.output_proj.weight": (256, 256),
    "pts_bbox_head.transformer.encoder.layers.2.ffns.0.layers.0.0.weight": (512, 256),
    "pts_bbox_head.transformer.encoder.layers.2.ffns.0.layers.1.weight": (256, 512),
    "pts_bbox_head.transformer.encoder.layers.2.norms.2.weight": (256,),
    "pts_bbox_head.transformer.decoder.layers.5.attentions.0.attn.in_proj_weight": (768, 256),
    "pts_bbox_head.transformer.decoder.layers.5.attentions.0.attn.out_proj.bias": (256,),
    "pts_bbox_head.transformer.decoder.layers.0.attentions.1.sampling_offsets.weight": (64, 256),
    "pts_bbox_head.transformer.decoder.layers.0.attentions.1.attention_weights.weight": (32, 256),
    "pts_bbox_head.transformer.decoder.layers.0.attentions.1.output_proj.weight": (256, 256),
}
BASE_ABSENT = [
    "img_backbone.layer2.0.conv2.conv_offset.weight",  # no DCN in stage 2
    "img_backbone.layer3.23.conv1.weight",  # 23 blocks in stage 3
    "img_neck.lateral_convs.3.conv.weight",  # 3 inputs, one extra output
    "pts_bbox_head.transformer.encoder.layers.6.norms.0.weight",
    "pts_bbox_head.cls_branches.6.0.weight",
]
TINY_KEYS = {
    "img_backbone.layer3.5.conv2.weight": (256, 256, 3, 3),  # ResNet-50: 6 blocks, no DCN
    "img_neck.lateral_convs.0.conv.weight": (256, 2048, 1, 1),  # C5 only
    "pts_bbox_head.bev_embedding.weight": (2500, 256),
    "pts_bbox_head.transformer.level_embeds": (4, 256),  # num_feature_levels=4 (default)
    "pts_bbox_head.transformer.encoder.layers.2.attentions.1.deformable_attention"
    ".sampling_offsets.weight": (128, 256),  # 8 heads x 1 level x 8 points x 2
}
TINY_ABSENT = [
    "img_backbone.layer3.5.conv2.conv_offset.weight",
    "img_backbone.layer3.6.conv1.weight",
    "img_neck.fpn_convs.1.conv.weight",
    "pts_bbox_head.transformer.encoder.layers.3.norms.0.weight",
]


def _meta_model(name: str) -> BEVFormer:
    with torch.device("meta"):
        return BEVFormer(CONFIGS[name])


@pytest.mark.parametrize(("name", "keys", "absent"), [("base", BASE_KEYS, BASE_ABSENT),
                                                       ("tiny", TINY_KEYS, TINY_ABSENT)])  # fmt: skip
def test_official_layout_matches_the_hand_written_keys(name, keys, absent):
    shapes = official_key_shapes(CONFIGS[name])
    for key, shape in keys.items():
        assert shapes.get(key) == shape, key
    for key in absent:
        assert key not in shapes


@pytest.mark.parametrize("name", ["test", "nano", "tiny", "small", "base"])
def test_model_state_dict_is_the_official_layout(name):
    model = _meta_model(name)
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    official = official_key_shapes(CONFIGS[name])
    report = compare(ours, {k: s for k, s in official.items()})
    assert report.ok, report.summary()
    assert report.loaded == len(ours) == len(official)
    for key, shape in (BASE_KEYS if name == "base" else {}).items():
        assert ours[map_key(key)] == shape


def test_load_roundtrip_with_module_prefix(tmp_path):
    src = build_model("test")
    with torch.no_grad():
        for p in src.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / "bevformer_test.pth"
    torch.save({"meta": {"epoch": 24}, "state_dict": {f"module.{k}": v for k, v in
                                                        src.state_dict().items()}}, path)  # fmt: skip
    loaded = build_model("test", checkpoint=path)
    assert loaded.load_report.ok and loaded.load_report.loaded == len(src.state_dict())
    x = src.example_inputs()
    a, b = src(x), loaded(x)
    torch.testing.assert_close(torch.from_numpy(a.scores), torch.from_numpy(b.scores))
    assert not torch.equal(
        torch.from_numpy(a.scores), torch.from_numpy(build_model("test")(x).scores)
    )


def test_wrong_model_checkpoint_is_rejected_with_a_report(tmp_path):
    path = tmp_path / "test.pth"
    torch.save(build_model("test").state_dict(), path)
    nano = build_model("nano")
    before = {k: v.clone() for k, v in nano.state_dict().items()}
    with pytest.raises(CheckpointError, match="mis-shaped") as err:
        load_checkpoint(nano, path)
    assert "looks like BEVFormer-test" in str(err.value)
    assert all(torch.equal(v, before[k]) for k, v in nano.state_dict().items())  # untouched


def test_missing_unexpected_and_unreadable(tmp_path):
    sd = build_model("test").state_dict()
    key = "pts_bbox_head.transformer.cams_embeds"
    partial = {k: v for k, v in sd.items() if k != key}
    partial["pts_pts_branch.weight"] = torch.zeros(1)
    p = tmp_path / "partial.pth"
    torch.save(partial, p)
    with pytest.raises(CheckpointError) as err:
        build_model("test", checkpoint=p)
    msg = str(err.value)
    assert "1 missing keys: " + key in msg and "1 unexpected keys: pts_pts_branch.weight" in msg
    bad = tmp_path / "garbage.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        build_model("test", checkpoint=bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        build_model("test", checkpoint=tmp_path / "nope.pth")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="no state dict"):
        build_model("test", checkpoint=tmp_path / "list.pth")


LAYOUT_FILE = Path(__file__).parent / "data" / "bevformer_official_layout.json"
# Pinned: the independent derivation's key counts (parameters and buffers).
OFFICIAL_COUNTS = {"tiny": 643, "small": 1001, "base": 1089}


def _official_layout(name: str) -> dict[str, tuple[int, ...]]:
    data = json.loads(LAYOUT_FILE.read_text())
    return {k: tuple(v) for k, v in data["layouts"][name].items()}


def test_layout_file_has_the_pinned_counts():
    data = json.loads(LAYOUT_FILE.read_text())
    assert data["counts"] == OFFICIAL_COUNTS
    assert {n: len(keys) for n, keys in data["layouts"].items()} == OFFICIAL_COUNTS


@pytest.mark.parametrize("name", ["tiny", "small", "base"])
def test_model_state_dict_is_the_independently_derived_layout(name):
    model = _meta_model(name)
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}  # parameters and buffers
    official = _official_layout(name)
    assert len(ours) == OFFICIAL_COUNTS[name]
    assert sorted(set(official) - set(ours)) == [] and sorted(set(ours) - set(official)) == []
    wrong = {k: (official[k], ours[k]) for k in official if official[k] != ours[k]}
    assert wrong == {}
    assert official["pts_bbox_head.transformer.level_embeds"] == (4, 256)


@pytest.mark.parametrize("name", ["tiny", "small", "base"])
def test_guess_config_names_the_independent_layouts(name):
    assert guess_config(_official_layout(name)) == name
    shapes = dict(_official_layout(name))
    shapes["pts_bbox_head.transformer.level_embeds"] = (1, 256)  # the old, wrong allocation
    assert guess_config(shapes) is None


def _mmcv_like_file(path: Path, layout: dict[str, tuple[int, ...]], seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    state = {
        f"module.{k}" if i % 7 == 0 else k: (
            torch.zeros((), dtype=torch.int64)
            if k.endswith("num_batches_tracked")
            else torch.randn(shape, generator=gen)
        )
        for i, (k, shape) in enumerate(layout.items())
    }
    meta = {"mmcv_version": "1.4.0", "CLASSES": ("car", "truck"), "epoch": 24, "iter": 84408}
    torch.save({"meta": meta, "state_dict": state}, path)
    return state


def test_a_file_with_the_official_tiny_layout_loads(tmp_path):
    path = tmp_path / "bevformer_tiny_epoch_24.pth"
    state = _mmcv_like_file(path, _official_layout("tiny"))
    model = build_model("tiny", checkpoint=path)
    rep = model.load_report
    assert rep.ok and rep.loaded == OFFICIAL_COUNTS["tiny"] and not rep.unpickled_fully
    own = model.state_dict()
    for key in ("pts_bbox_head.transformer.level_embeds", "img_backbone.layer4.2.conv3.weight"):
        want = state.get(key, state.get(f"module.{key}"))
        assert torch.equal(own[key], want), key
    # Into another configuration: rejected, and the report names the file's configuration.
    with pytest.raises(CheckpointError, match="looks like BEVFormer-tiny"):
        load_checkpoint(_meta_model("small"), path)


class Pickled:
    """Not on torch's weights_only allowlist (like mmcv's ConfigDict in a checkpoint's meta)."""

    unpickled = 0

    def __init__(self, text: str = "cfg") -> None:
        self.text = text

    def __setstate__(self, state) -> None:
        Pickled.unpickled += 1
        self.__dict__.update(state)


def test_a_pickled_object_is_refused_unless_trusted(tmp_path):
    src = build_model("test")
    path = tmp_path / "mmcv_meta.pth"
    torch.save({"meta": {"config": Pickled()}, "state_dict": src.state_dict()}, path)
    Pickled.unpickled = 0
    with pytest.raises(CheckpointError) as err:
        build_model("test", checkpoint=path)
    msg = str(err.value)
    assert str(path) in msg and "--trust-checkpoint" in msg and "Pickled" in msg
    assert "\n" not in msg and len(msg) < 600
    assert Pickled.unpickled == 0  # never unpickled silently
    model = build_model("test", checkpoint=path, trust_checkpoint=True)
    assert Pickled.unpickled == 1
    assert model.load_report.ok and model.load_report.unpickled_fully
    obj, unpickled = read_checkpoint(path, trust=True)
    assert unpickled and obj["meta"]["config"].text == "cfg"
    # A weights-only file loads without the flag and reports it was not unpickled fully.
    plain = tmp_path / "plain.pth"
    torch.save({"meta": {"epoch": 1}, "state_dict": src.state_dict()}, plain)
    assert read_checkpoint(plain, trust=True)[1] is False


def test_temporal_shift_defaults_and_override():
    for name in ("tiny", "small", "base"):  # their released checkpoints: the 2022 code
        assert CONFIGS[name].temporal_shift == TemporalShift.V1_2022
    for name in ("test", "nano"):  # no released weights: the corrected geometry
        assert CONFIGS[name].temporal_shift == TemporalShift.V2_2023
    assert build_model("test", temporal_shift="2022").config.temporal_shift == "2022"
    with pytest.raises(ValueError, match="unknown temporal shift '2024'; expected 2022 or 2023"):
        build_model("test", temporal_shift="2024")


@pytest.mark.parametrize("settings_cls", [VehicleSettings, CloudSettings])
def test_node_settings_carry_the_trust_flag_and_the_shift(settings_cls):
    s = settings_cls(insecure=True)
    assert s.trust_checkpoint is False and s.temporal_shift is None  # never unpickle by default
    s = settings_cls(trust_checkpoint=True, temporal_shift="2022", insecure=True)
    assert s.trust_checkpoint and s.temporal_shift == "2022"
    with pytest.raises(ValueError, match="temporal_shift"):
        settings_cls(temporal_shift="2021", insecure=True)


@pytest.mark.skipif(
    not os.environ.get("BEVSPLIT_BEVFORMER_SOURCE"),
    reason="set BEVSPLIT_BEVFORMER_SOURCE to a BEVFormer checkout or git directory",
)
def test_the_derivation_script_reproduces_the_layout_file(tmp_path):
    out = tmp_path / "layout.json"
    script = Path(__file__).parent.parent / "scripts" / "derive_checkpoint_layout.py"
    cmd = [sys.executable, str(script), os.environ["BEVSPLIT_BEVFORMER_SOURCE"], "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    assert json.loads(out.read_text())["layouts"] == json.loads(LAYOUT_FILE.read_text())["layouts"]
