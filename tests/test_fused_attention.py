"""The fused deformable attention kernel against the pure-torch reference (softmax, grid_sample)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.compute import fused_attention
from common.compute.fused_attention import (
    KernelUnavailable,
    fused_attend,
    install,
    missing_toolchain,
)
from common.perception.model import build_model
from common.perception.model.attention import (
    CustomMSDeformableAttention,
    MSDeformableAttention3D,
    TemporalSelfAttention,
    deform_attend,
)

if missing_toolchain():
    pytest.skip(f"cannot build the kernel: {missing_toolchain()}", allow_module_level=True)

KINDS = (TemporalSelfAttention, MSDeformableAttention3D, CustomMSDeformableAttention)


@pytest.fixture(scope="module")
def fused():
    return fused_attend()  # a build failure fails the tests: the compiler and ninja are here


def _case(seed, n, q, m, d, shapes, p, per_level, z, spread=0.3):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in shapes)
    nl = len(shapes)
    value = torch.randn(n, s, m, d, generator=g)
    ref = torch.rand(n, q, nl if per_level else 1, z, 2, generator=g) * (1 + 2 * spread) - spread
    offsets = torch.randn(n, q, m, nl, p, 2, generator=g) * 2.0
    logits = torch.randn(n, q, m, nl * p, generator=g) * 3.0
    return value, ref, offsets, logits


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(1, 3),
    q=st.integers(1, 10),
    m=st.integers(1, 4),
    d=st.sampled_from([1, 3, 16, 32, 64, 70]),
    shapes=st.lists(st.tuples(st.integers(1, 9), st.integers(1, 9)), min_size=1, max_size=3),
    points=st.sampled_from([(1, 1), (2, 1), (4, 2), (8, 4), (3, 3)]),
    per_level=st.booleans(),
)
def test_fused_equals_reference(fused, seed, n, q, m, d, shapes, points, per_level):
    """Any sizes (the specialised head widths 16/32/64 and others), one reference per level or
    one for all, Z anchors shared by the points, points inside, on the edge of and outside the
    maps: the reference's values within float32 rounding."""
    p, z = points
    value, ref, offsets, logits = _case(seed, n, q, m, d, shapes, p, per_level, z)
    want = deform_attend(value, shapes, ref, offsets, logits)
    got = fused(value, shapes, ref, offsets, logits)
    assert got.shape == want.shape == (n, q, m * d)
    assert float((got - want).abs().max()) <= 1e-5 * max(1.0, float(want.abs().max()))


def test_pixel_centres_edges_and_far_points(fused):
    """Points at pixel centres (one pixel), on the borders, half a pixel outside (partly zero)
    and far outside (zero): as grid_sample with zeros padding."""
    shapes = [(4, 6)]
    value = torch.arange(4 * 6 * 2, dtype=torch.float32).view(1, 24, 1, 2)
    xs = torch.tensor([0.5 / 6, 1.0, 0.0, -0.5 / 6, 1 + 0.25 / 6, 7.0, -3.0, 3.5 / 6])
    ys = torch.tensor([0.5 / 4, 0.0, 1.0, 0.5 / 4, 2.5 / 4, 0.5, 0.5, 3.5 / 4])
    ref = torch.stack([xs, ys], -1).view(1, 8, 1, 1, 2)
    offsets = torch.zeros(1, 8, 1, 1, 1, 2)
    logits = torch.zeros(1, 8, 1, 1)
    want = deform_attend(value, shapes, ref, offsets, logits)
    got = fused(value, shapes, ref, offsets, logits)
    assert torch.allclose(got, want, atol=1e-5)
    assert torch.equal(got[0, 5], torch.zeros(2)) and torch.equal(got[0, 6], torch.zeros(2))
    assert torch.allclose(
        got[0, 0], value[0, 0, 0], atol=1e-6
    )  # the first pixel's centre: that pixel


def test_other_dtypes_use_the_reference(fused):
    terms = [t.double() for t in _case(1, 1, 5, 2, 4, [(3, 3)], 2, False, 1)]
    value, ref, offsets, logits = terms
    want = deform_attend(value, [(3, 3)], ref, offsets, logits)
    assert torch.equal(fused(value, [(3, 3)], ref, offsets, logits), want)


def test_mismatched_inputs_are_refused(fused):
    value, ref, offsets, logits = _case(2, 1, 5, 2, 4, [(3, 3)], 2, False, 1)
    with pytest.raises(RuntimeError, match="spatial shapes cover"):
        fused(value, [(3, 4)], ref, offsets, logits)
    with pytest.raises(RuntimeError, match="logits must be"):
        fused(value, [(3, 3)], ref, offsets, logits[..., :1])
    with pytest.raises(RuntimeError, match="Z dividing the points"):
        fused(value, [(3, 3)], torch.rand(1, 5, 1, 3, 2), offsets, logits)


def test_the_engine_model_attends_as_the_reference_model(fused):
    """The test model with the kernel installed gives the reference model's BEV and scores."""
    from common.compute.parts import CloudPart, cloud_example

    model = build_model("test")
    fast = build_model("test")
    assert install(fast, fused) == sum(isinstance(m, KINDS) for m in fast.modules()) > 0
    inputs = cloud_example(model, 6, with_prev=True)
    with torch.inference_mode():
        want = CloudPart(model, 6)(*inputs)
        got = CloudPart(fast, 6)(*inputs)
    for w, g in zip(want, got, strict=True):
        assert float((w - g).abs().max()) <= 1e-4
    fresh = [m for m in build_model("test").modules() if isinstance(m, KINDS)]
    assert all(m.attend is deform_attend for m in fresh)  # the class default is untouched


def test_an_engine_without_the_kernel_says_so_and_uses_the_reference(monkeypatch, capsys):
    from common.compute.compiled import CompiledParts

    monkeypatch.setattr(fused_attention, "_built", {"error": "no compiler here"})
    with pytest.raises(KernelUnavailable, match="no compiler here"):
        fused_attend()
    parts = CompiledParts(build_model("test"))
    assert parts.describe()["fused_attention"] == "unavailable"
    assert "no compiler here" in capsys.readouterr().err
    assert all(m.attend is deform_attend for m in parts.model.modules() if isinstance(m, KINDS))


def test_a_missing_toolchain_is_named(monkeypatch):
    monkeypatch.setattr(fused_attention.shutil, "which", lambda name: None)
    monkeypatch.setattr(fused_attention, "_built", {})
    monkeypatch.setattr(fused_attention.sys, "executable", "/nonexistent/python")
    assert missing_toolchain() == "ninja is not installed (pip install ninja)"
    with pytest.raises(KernelUnavailable, match="ninja is not installed"):
        fused_attend()


def test_non_finite_points_contribute_nothing(fused):
    """Offsets that overflowed to inf or became NaN read nothing (no index is formed from them):
    the other points' sum, as if those points were outside the maps."""
    value, ref, offsets, logits = _case(3, 1, 6, 2, 16, [(5, 7)], 4, False, 1)
    bad = offsets.clone()
    bad[0, :3, :, 0, 0, 0] = float("inf")
    bad[0, 3:, :, 0, 0, 1] = float("nan")
    far = offsets.clone()
    far[0, :, :, 0, 0, :] = 1e6  # the same points, far outside
    got = fused(value, [(5, 7)], ref, bad, logits)
    assert torch.isfinite(got).all()
    assert torch.allclose(got, fused(value, [(5, 7)], ref, far, logits), atol=1e-6)
