"""DCNv2 exported as one ONNX ``DeformConv``: ONNX Runtime computes what the torch module does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.compute.export import OPSET, _translations
from common.perception.model.dcn import ModulatedDeformConv2d

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


class _Wrap(nn.Module):
    def __init__(self, dcn: ModulatedDeformConv2d) -> None:
        super().__init__()
        self.dcn = dcn

    def forward(self, x):
        return self.dcn(x)


@pytest.mark.parametrize(
    ("stride", "padding", "dilation", "bias", "spread"),
    [(1, 1, 1, False, 0.5), (2, 1, 1, True, 2.0), (1, 2, 2, True, 4.0), (1, 1, 1, True, 12.0)],
)
def test_deform_conv_in_onnxruntime_equals_the_module(
    tmp_path, stride, padding, dilation, bias, spread
):
    torch.manual_seed(stride * 10 + dilation)
    dcn = ModulatedDeformConv2d(
        5, 7, 3, stride=stride, padding=padding, dilation=dilation, bias=bias
    )
    # Offsets up to ``spread`` pixels (the largest reach far outside the 9x11 map) and masks away
    # from 0.5, so sampling, zero padding and modulation all matter.
    nn.init.normal_(dcn.conv_offset.weight, std=spread / 10)
    nn.init.normal_(dcn.conv_offset.bias, std=spread / 4)
    if bias:
        nn.init.normal_(dcn.bias)
    x = torch.randn(2, 5, 9, 11)
    with torch.inference_mode():
        ref = dcn(x)
        dcn.as_op = True  # the operator the export maps to DeformConv: the same arithmetic in torch
        same = dcn(x)
    assert torch.equal(ref, same)
    path = tmp_path / "dcn.onnx"
    torch.onnx.export(
        _Wrap(dcn).eval(), (x,), str(path), dynamo=True, opset_version=OPSET,
        custom_translation_table=_translations(), input_names=["x"], output_names=["y"],
    )  # fmt: skip
    model = onnx.load(str(path))
    assert "DeformConv" in {n.op_type for n in model.graph.node}
    assert "GridSample" not in {n.op_type for n in model.graph.node}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (y,) = sess.run(None, {"x": x.numpy()})
    assert y.shape == tuple(ref.shape)
    np.testing.assert_allclose(y, ref.numpy(), rtol=0, atol=1e-5)
