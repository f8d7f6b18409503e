"""The fused deformable attention kernel against the pure-torch reference (grid_sample)."""

from __future__ import annotations

import shutil

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.compute import fused_attention
from common.compute.fused_attention import KernelUnavailable, fused_sampler, install
from common.perception.model import build_model
from common.perception.model.attention import (
    CustomMSDeformableAttention,
    MSDeformableAttention3D,
    TemporalSelfAttention,
    ms_deform_attn,
)

if not (shutil.which("c++") or shutil.which("g++")) or not shutil.which("ninja"):
    pytest.skip("building the kernel needs a C++ compiler and ninja", allow_module_level=True)


@pytest.fixture(scope="module")
def fused():
    return fused_sampler()  # a build failure here fails the tests: compiler and ninja are present


def _case(seed, n, q, m, d, shapes, p, spread=0.3):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in shapes)
    value = torch.randn(n, s, m, d, generator=g)
    locs = torch.rand(n, q, m, len(shapes), p, 2, generator=g) * (1 + 2 * spread) - spread
    weights = torch.rand(n, q, m, len(shapes), p, generator=g)
    return value, locs, weights


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(1, 3),
    q=st.integers(1, 12),
    m=st.integers(1, 4),
    d=st.sampled_from([1, 3, 16, 32, 64, 70]),
    shapes=st.lists(st.tuples(st.integers(1, 9), st.integers(1, 9)), min_size=1, max_size=3),
    p=st.integers(1, 5),
)
def test_fused_equals_reference(fused, seed, n, q, m, d, shapes, p):
    """Any sizes (the specialised head widths 16/32/64 and others), points inside, on the edge
    of and outside the maps: the reference's sums within float32 rounding."""
    value, locs, weights = _case(seed, n, q, m, d, shapes, p)
    ref = ms_deform_attn(value, shapes, locs, weights)
    got = fused(value, shapes, locs, weights)
    assert got.shape == ref.shape == (n, q, m * d)
    assert float((got - ref).abs().max()) <= 1e-5 * max(1.0, float(ref.abs().max()))


def test_pixel_centres_edges_and_far_points(fused):
    """Points at pixel centres (one corner), on the borders, half a pixel outside (partly
    zero) and far outside (zero): as grid_sample with zeros padding."""
    shapes = [(4, 6)]
    value = torch.arange(4 * 6 * 2, dtype=torch.float32).view(1, 24, 1, 2)
    xs = torch.tensor([0.5 / 6, 1.0, 0.0, -0.5 / 6, 1 + 0.25 / 6, 7.0, -3.0, 3.5 / 6])
    ys = torch.tensor([0.5 / 4, 0.0, 1.0, 0.5 / 4, 2.5 / 4, 0.5, 0.5, 3.5 / 4])
    locs = torch.stack([xs, ys], -1).view(1, 8, 1, 1, 1, 2)
    weights = torch.ones(1, 8, 1, 1, 1)
    ref = ms_deform_attn(value, shapes, locs, weights)
    got = fused(value, shapes, locs, weights)
    assert torch.allclose(got, ref, atol=1e-5)
    assert torch.equal(got[0, 5], torch.zeros(2)) and torch.equal(got[0, 6], torch.zeros(2))
    assert torch.allclose(got[0, 0], value[0, 0, 0])  # the first pixel's centre: that pixel


def test_other_dtypes_use_the_reference(fused):
    value, locs, weights = _case(1, 1, 5, 2, 4, [(3, 3)], 2)
    value, locs, weights = value.double(), locs.double(), weights.double()
    assert torch.equal(
        fused(value, [(3, 3)], locs, weights), ms_deform_attn(value, [(3, 3)], locs, weights)
    )


def test_mismatched_inputs_are_refused(fused):
    value, locs, weights = _case(2, 1, 5, 2, 4, [(3, 3)], 2)
    with pytest.raises(RuntimeError, match="spatial shapes cover"):
        fused(value, [(3, 4)], torch.rand(1, 5, 2, 1, 2, 2), weights)
    with pytest.raises(RuntimeError, match="weights must be"):
        fused(value, [(3, 3)], locs, weights[:, :4])


def test_install_sets_every_attention_module_of_a_copy_only(fused):
    model = build_model("test")
    kinds = (TemporalSelfAttention, MSDeformableAttention3D, CustomMSDeformableAttention)
    modules = [m for m in model.modules() if isinstance(m, kinds)]
    assert install(model, fused) == len(modules) > 0
    assert all(m.sampler is fused for m in modules)
    assert build_model("test").pts_bbox_head.transformer is not None
    fresh = [m for m in build_model("test").modules() if isinstance(m, kinds)]
    assert all(m.sampler is ms_deform_attn for m in fresh)  # the class default is untouched


def test_an_engine_without_the_kernel_says_so_and_uses_the_reference(monkeypatch, capsys):
    from common.compute.compiled import CompiledParts

    monkeypatch.setattr(fused_attention, "_built", {"error": "no compiler here"})
    with pytest.raises(KernelUnavailable, match="no compiler here"):
        fused_sampler()
    parts = CompiledParts(build_model("test"))
    assert parts.describe()["fused_attention"] == "unavailable"
    assert "no compiler here" in capsys.readouterr().err
    kinds = (TemporalSelfAttention, MSDeformableAttention3D, CustomMSDeformableAttention)
    assert all(m.sampler is ms_deform_attn for m in parts.model.modules() if isinstance(m, kinds))
