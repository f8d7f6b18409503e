"""``all_finite``: the cloud's check of a split tensor, one reduction instead of a boolean copy."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.perception.model.features import all_finite

_SPECIAL = st.sampled_from([float("nan"), float("inf"), float("-inf")])


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(0, 300),
    dtype=st.sampled_from([torch.float32, torch.float16, torch.bfloat16, torch.float64]),
    specials=st.lists(st.tuples(st.integers(0, 10**6), _SPECIAL), max_size=3),
    seed=st.integers(0, 2**31 - 1),
    big=st.booleans(),
)
def test_all_finite_agrees_with_isfinite(n, dtype, specials, seed, big):
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(n, generator=g, dtype=torch.float64)
    if big:  # values at the dtype's edge are still finite
        t = t.sign() * torch.finfo(dtype).max
    t = t.to(dtype)
    for pos, v in specials:
        if n:
            t[pos % n] = v
    assert all_finite(t) == bool(torch.isfinite(t).all())


def test_all_finite_on_a_shaped_tensor_with_one_nan():
    t = torch.zeros(6, 4, 5, 7)
    assert all_finite(t)
    t[5, 3, 4, 6] = float("nan")
    assert not all_finite(t)
    t[5, 3, 4, 6] = float("-inf")
    assert not all_finite(t)


def test_all_finite_finds_one_bad_value_anywhere_in_a_split_sized_tensor():
    # Large enough for every vectorised and threaded reduction path, and its tails.
    g = torch.Generator().manual_seed(0)
    t = torch.randn(6, 64, 32, 57, generator=g)
    positions = [0, 1, t.numel() - 1, t.numel() // 2 + 7]
    positions += torch.randint(0, t.numel(), (6,), generator=g).tolist()
    flat = t.view(-1)
    for pos in positions:
        for bad in (float("nan"), float("inf"), float("-inf")):
            old = float(flat[pos])
            flat[pos] = bad
            assert not all_finite(t), (pos, bad)
            flat[pos] = old
    assert all_finite(t)
