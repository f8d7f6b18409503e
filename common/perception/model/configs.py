"""Model configurations: the official BEVFormer tiny/small/base and two CPU-sized variants.

The official values were read from fundamentalvision/BEVFormer,
``projects/configs/bevformer/bevformer_{tiny,small,base}.py``:

- tiny: ResNet-50 (pytorch style, no DCN), only C5 (``out_indices=(3,)``) into a 1-level FPN,
  test images 1600x900 scaled by 0.5 and padded to a multiple of 32 (800x480), BEV 50x50,
  3 encoder layers, torchvision normalisation (RGB, mean/std).
- small: ResNet-101 (caffe style) with DCNv2 in stages 3 and 4, only C5, 1-level FPN, images scaled
  by 0.8 and padded (1280x736), BEV 150x150, 3 encoder layers, caffe normalisation (BGR, mean only).
- base: ResNet-101-DCN (caffe style, DCNv2 in stages 3 and 4), C3-C5 into a 4-level FPN
  (``add_extra_convs='on_output'``, ``relu_before_extra_convs=True``), 1600x900 padded to 1600x928,
  BEV 200x200, 6 encoder layers.
- all three: ``level_embeds`` of 4 rows (``PerceptionTransformer(num_feature_levels=4)``, the
  default no config overrides; tiny and small use row 0 only), the 2022 temporal shift (their
  checkpoints were trained with it, see :class:`TemporalShift`), 256-d embeddings, 8 heads, FFN 512, 6 decoder layers, 900 queries, 10 classes,
  4 points per pillar, 8 sampling points in spatial cross-attention, 4 in temporal self-attention
  and in the decoder, top-300 NMS-free decoding, point-cloud range [-51.2, -51.2, -5, 51.2, 51.2, 3],
  post-centre range [-61.2, -61.2, -10, 61.2, 61.2, 10], ``rotate_center=[100, 100]`` (the
  transformer's default, used unchanged by every official config).

``nano``, ``micro`` and ``test`` keep base's structure (caffe-style bottleneck ResNet with the ResNet-50 block
layout 3+4+6+3 = 16 blocks, DCNv2 in stages 3-4, C3-C5 into a 4-level FPN, temporal self-attention,
spatial cross-attention, deformable decoder with box refinement) with narrower channels, smaller
images, a smaller BEV grid and fewer layers and queries. ``micro`` is nano sized for training on
a CPU (:mod:`common.perception.training`): nano's widths at half its camera image (126x224, 0.14 of
nuScenes' 1600x900, padded to 128x224), a 25x25 BEV, 2 encoder and 3 decoder layers, 150 queries.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
CAFFE_NORM = ((103.530, 116.280, 123.675), (1.0, 1.0, 1.0), False)
TORCHVISION_NORM = ((123.675, 116.28, 103.53), (58.395, 57.12, 57.375), True)


class TemporalShift(StrEnum):
    """How the temporal self-attention's reference points follow the ego motion.

    ``V1_2022``: the code the released checkpoints were trained with (2022) writes
    ``shift_ref_2d = ref_2d`` and shifts it in place, so both halves of the hybrid reference points
    (the previous BEV's and the current query's) move by the shift, with or without a previous BEV.
    ``V2_2023``: upstream's 2023 "V2" commit writes ``ref_2d.clone()``: only the previous BEV's half
    moves, as the paper describes.
    """

    V1_2022 = "2022"
    V2_2023 = "2023"

    @classmethod
    def parse(cls, text: str) -> TemporalShift:
        try:
            return cls(str(text))
        except ValueError:
            raise ValueError(
                f"unknown temporal shift {str(text)[:20]!r}; expected 2022 or 2023"
            ) from None


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the architecture and the input geometry."""

    name: str
    # backbone
    depth: int  # 50 or 101 (block layout below)
    stage_blocks: tuple[int, int, int, int]
    base_width: int  # stem channels and the planes of stage 1 (64 in torchvision's ResNet)
    style: str  # "pytorch": stride in the 3x3 conv; "caffe": stride in the first 1x1 conv
    stage_with_dcn: tuple[bool, bool, bool, bool]
    out_indices: tuple[int, ...]  # backbone stages (0-based) the neck uses: 1,2,3 = C3,C4,C5
    # neck
    num_outs: int  # FPN output levels (extra levels come from the last output, "on_output")
    # input
    image_size: tuple[int, int]  # (H, W) of the padded network input
    original_size: tuple[int, int]  # (H, W) of the scaled camera image before padding
    num_cams: int = 6
    img_norm: tuple[tuple[float, ...], tuple[float, ...], bool] = CAFFE_NORM  # mean, std, to_rgb
    # transformer
    # PerceptionTransformer's ``num_feature_levels`` (rows of ``level_embeds``): 4 by default and
    # never overridden by the official configs, so tiny and small (1 FPN level) carry 4 rows and
    # use the first ``num_levels``.
    num_feature_levels: int = 4
    temporal_shift: TemporalShift = TemporalShift.V2_2023
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    bev_h: int = 200
    bev_w: int = 200
    encoder_layers: int = 6
    decoder_layers: int = 6
    num_points_in_pillar: int = 4
    sca_points: int = 8
    tsa_points: int = 4
    decoder_points: int = 4
    num_query: int = 900
    num_classes: int = 10
    max_num: int = 300
    pc_range: tuple[float, ...] = PC_RANGE
    post_center_range: tuple[float, ...] = POST_CENTER_RANGE
    rotate_center: tuple[float, float] = (100.0, 100.0)
    can_bus_dims: int = 18

    @property
    def num_blocks(self) -> int:
        return sum(self.stage_blocks)

    @property
    def stage_ends(self) -> tuple[int, ...]:
        """Block number (1-based) after which each stage's output is complete."""
        ends, total = [], 0
        for n in self.stage_blocks:
            total += n
            ends.append(total)
        return tuple(ends)

    @property
    def num_levels(self) -> int:
        return self.num_outs

    def stage_channels(self, stage: int) -> int:
        return self.base_width * (2**stage) * 4

    def replace(self, **changes) -> ModelConfig:
        return replace(self, **changes)


def _official(name: str, **kw) -> ModelConfig:
    # The released tiny/small/base checkpoints were trained with the 2022 in-place shift.
    return ModelConfig(name=name, base_width=64, temporal_shift=TemporalShift.V1_2022, **kw)


#: nano: base's structure at a CPU's size (the module docstring).
_NANO = ModelConfig(
    name="nano",
    depth=50,
    stage_blocks=(3, 4, 6, 3),
    base_width=16,
    style="caffe",
    stage_with_dcn=(False, False, True, True),
    out_indices=(1, 2, 3),
    num_outs=4,
    image_size=(256, 448),
    original_size=(252, 448),
    embed_dims=128,
    ffn_dims=256,
    bev_h=50,
    bev_w=50,
    encoder_layers=3,
    decoder_layers=6,
    num_query=600,
    max_num=300,
    rotate_center=(25.0, 25.0),
)


CONFIGS: dict[str, ModelConfig] = {
    "tiny": _official(
        "tiny",
        depth=50,
        stage_blocks=(3, 4, 6, 3),
        style="pytorch",
        stage_with_dcn=(False, False, False, False),
        out_indices=(3,),
        num_outs=1,
        image_size=(480, 800),
        original_size=(450, 800),
        img_norm=TORCHVISION_NORM,
        bev_h=50,
        bev_w=50,
        encoder_layers=3,
    ),
    "small": _official(
        "small",
        depth=101,
        stage_blocks=(3, 4, 23, 3),
        style="caffe",
        stage_with_dcn=(False, False, True, True),
        out_indices=(3,),
        num_outs=1,
        image_size=(736, 1280),
        original_size=(720, 1280),
        bev_h=150,
        bev_w=150,
        encoder_layers=3,
    ),
    "base": _official(
        "base",
        depth=101,
        stage_blocks=(3, 4, 23, 3),
        style="caffe",
        stage_with_dcn=(False, False, True, True),
        out_indices=(1, 2, 3),
        num_outs=4,
        image_size=(928, 1600),
        original_size=(900, 1600),
        bev_h=200,
        bev_w=200,
        encoder_layers=6,
    ),
    "nano": _NANO,
    # micro and test: nano made smaller (its block layout, DCN and 4-level FPN; smaller images
    # and BEV, fewer layers and queries; test narrower too).
    "micro": _NANO.replace(
        name="micro",
        image_size=(128, 224),
        original_size=(126, 224),
        bev_h=25,
        bev_w=25,
        encoder_layers=2,
        decoder_layers=3,
        num_query=150,
        max_num=100,
        rotate_center=(12.5, 12.5),
    ),
    "test": _NANO.replace(
        name="test",
        base_width=8,
        image_size=(64, 96),
        original_size=(64, 96),
        embed_dims=32,
        ffn_dims=64,
        bev_h=8,
        bev_w=8,
        encoder_layers=1,
        decoder_layers=2,
        num_query=40,
        max_num=20,
        rotate_center=(4.0, 4.0),
    ),
}

MODEL_NAMES: tuple[str, ...] = ("test", "nano", "tiny", "small", "base", "micro")


def get_config(name: str) -> ModelConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(MODEL_NAMES)}")
    return CONFIGS[name]
