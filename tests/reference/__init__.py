"""A literal port of the official BEVFormer inference path, for tests only.

Written from fundamentalvision/BEVFormer (``projects/mmdet3d_plugin/bevformer/modules/*``,
``dense_heads/bevformer_head.py``, ``core/bbox/coders/nms_free_coder.py``, ``core/bbox/util.py``)
and the mmcv 1.x / mmdet 2.x / torchvision pieces it calls (``multi_scale_deformable_attn_pytorch``,
``FFN``, ``MultiheadAttention``, ``BaseTransformerLayer``, ``LearnedPositionalEncoding``,
``torchvision.transforms.functional.rotate``), in pure torch and without the registries: the same
tensor layouts (sequence-first where upstream is), the same loops and in-place updates, the same
module names (so one state dict loads into it and into bevsplit's model). Nothing here imports
bevsplit; the comparison lives in ``tests/test_reference_bevformer.py``.
"""
