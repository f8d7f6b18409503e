"""The profiles shipped as package data: provenance and internal consistency."""

from __future__ import annotations

import pytest

from common.adaptation.profile import builtin_names, load_profile
from common.profiling.profiler import CLOUD_COMPONENTS, VEHICLE_COMPONENTS


@pytest.fixture(scope="module")
def nano():
    assert "nano-cpu" in builtin_names()
    return load_profile("nano-cpu")


def test_provenance(nano):
    src = nano.source
    assert src.kind == "measurement"
    assert src.model.startswith("nano") and "random weights" in src.model
    assert src.threads == 1 and src.device == "cpu" and src.date and src.hardware
    assert "zstd" in src.codec and "clip" in src.codec
    assert src.datagram_bytes == 1400  # the payloads are wire bits of 1400-byte datagrams
    assert nano.accuracy_metric.name.startswith("proxy:")  # random weights: never NDS


def test_covers_splits_1_to_5_at_three_precisions(nano):
    keys = {str(c.key) for c in nano.active()}
    assert keys == {f"split={k},{q}" for k in range(1, 6) for q in ("fp32", "fp16", "fp8")}
    for c in nano.configs:
        assert [x.name for x in c.components] == [*VEHICLE_COMPONENTS, *CLOUD_COMPONENTS, "c2v"]
        assert all(x.samples and x.samples >= 5 for x in c.components if x.name != "c2v")


def _by(nano):
    return {(c.split, c.precision): c for c in nano.configs}


def test_local_time_grows_with_depth_within_a_stage(nano):
    by = _by(nano)
    for q in ("fp32", "fp16", "fp8"):
        for a, b in ((1, 2), (2, 3), (4, 5)):  # nano's stage 1 is blocks 1-3, stage 2 starts at 4
            ca, cb = by[(a, q)].component("backbone"), by[(b, q)].component("backbone")
            assert cb.median_ms > ca.median_ms, (q, a, b)


def test_payload_shrinks_where_the_tensor_does(nano):
    by = _by(nano)
    for q in ("fp32", "fp16", "fp8"):
        # split 4 is the first block of stage 2: half the elements of stage 1's output
        assert by[(4, q)].payload_bits < 0.6 * by[(3, q)].payload_bits
    for k in range(1, 6):
        assert (
            by[(k, "fp32")].payload_bits
            > by[(k, "fp16")].payload_bits
            > by[(k, "fp8")].payload_bits
        )
