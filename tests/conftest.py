"""Shared test configuration: deterministic, single-threaded, no display."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The default world (and any other cache) goes to a folder of the test run, never the user's
# ~/.cache; each xdist worker renders what it needs once.
if "BEVSPLIT_CACHE" not in os.environ:
    import tempfile

    os.environ["BEVSPLIT_CACHE"] = tempfile.mkdtemp(prefix="bevsplit-test-cache-")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session", autouse=True)
def _torch_threads():
    """Tests run with one torch thread so several test processes can share two cores."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a hard dependency
        yield
        return
    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ../shared folder beside the checkout; tests that need it skip when it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not present")
    return SHARED
