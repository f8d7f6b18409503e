"""Small runs pinned by the digest of their telemetry: a speed-up of the simulation (memos,
caches, fewer allocations) must leave every line of every vehicle's telemetry as it was.

The digests were taken from the code before the speed work of 2026-12-24 (branch flowspeed);
a change that alters a result on purpose updates them, and says so."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from bevsplit.simulation import run_simulation
from bevsplit.simulation_settings import SimSettings

_BASE = dict(profile="paper", cell="shared", trace_cell="5g-mmwave-driving", duration_s=6.0)

CASES = {
    # flow level, loss and jitter: every draw of the cell and the engines
    "flow": (
        dict(_BASE, cell_model="flow", vehicles=4, seed=3, loss=0.01, up_jitter_ms=3.0),
        "ee77d4c0a0be386768d32b9a6e6c388024d5c4d27bca5b0328e0bd271fd3ccfd",
    ),
    # packet level, loss
    "packet": (
        dict(_BASE, cell_model="packet", vehicles=3, seed=5, loss=0.01),
        "de9ba9d6758b48f7f8b219a43d1699749bd5ed7414bce649d508cff70d5d5ea7",
    ),
    # flow level, the coordinated allocator, two cells
    "coordinated": (
        dict(_BASE, cell_model="flow", vehicles=4, cells=2, seed=7, adaptation="coordinated"),
        "efdd33630a1b3d683bceb2612415e6bc5031ee7cd4e9a3d34b7e34aaa7c12c1c",
    ),
}


def telemetry_digest(out: Path, vehicles: int) -> str:
    h = hashlib.sha256()
    for vid in range(1, vehicles + 1):
        h.update((out / f"vehicle-{vid}" / "telemetry.jsonl").read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_small_run_gives_the_pinned_telemetry(tmp_path, name):
    fields, digest = CASES[name]
    summary = run_simulation(SimSettings(out=tmp_path / name, **fields))
    got = telemetry_digest(tmp_path / name, fields["vehicles"])
    assert summary["frames"] == fields["vehicles"] * 60
    assert got == digest, (name, got, json.dumps(summary["by_vehicle"]["1"])[:200])
