"""Benchmark of the CPM codec: encode and decode time and size for 1..255 perceived objects.

Target (issue 5): a 100-object CPM encodes and decodes in under 5 ms. For comparison the table also
times asn1tools alone on the same perceived object container (what the fast container codec in
``common/perception/cpm/uper_objects.py`` replaces), and the one-off compile of the modules.
"""

from __future__ import annotations

import statistics
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from asn1 import module_paths
from bevsplit.benchmarks.report import BenchError, emit
from common.perception.cpm import StationState, cpm_spec, decode_cpm, encode_cpm
from common.perception.cpm.encoder import MAX_OBJECTS_PER_MESSAGE, perceived_objects
from common.perception.cpm.spec import compile_modules
from common.perception.detections import CLASS_NAMES, Detections

COUNTS = (1, 10, 50, 100, 255)
TARGET_MS = 5.0


def _detections(n: int, seed: int) -> Detections:
    rng = np.random.default_rng(seed)
    return Detections(
        centers=rng.uniform(-51.2, 51.2, (n, 3)) * [1, 1, 0.05],
        sizes=rng.uniform(0.3, 12.0, (n, 3)),
        yaw=rng.uniform(-np.pi, np.pi, n),
        velocity=rng.normal(0, 5, (n, 2)),
        scores=rng.uniform(0.05, 1.0, n),
        labels=rng.integers(0, len(CLASS_NAMES), n),
    )


def _round_ms(fn, rounds: int, number: int) -> list[float]:
    """Mean time per call (ms) of each of ``rounds`` rounds of ``number`` calls."""
    per = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        per.append((time.perf_counter() - t0) / number * 1e3)
    return per


def _median_ms(fn, rounds: int, number: int) -> float:
    return statistics.median(_round_ms(fn, rounds, number))


def run(
    json_out: Path | None = None, rounds: int = 7, counts: tuple[int, ...] = COUNTS
) -> list[dict]:
    if rounds < 1:
        raise BenchError(f"--rounds must be at least 1, got {rounds}")
    if not counts or any(not 1 <= n <= MAX_OBJECTS_PER_MESSAGE for n in counts):
        raise BenchError(
            f"object counts must be within 1..{MAX_OBJECTS_PER_MESSAGE}, got {list(counts)}"
        )
    t0 = time.perf_counter()
    compile_modules(module_paths())
    compile_ms = (time.perf_counter() - t0) * 1e3
    spec = cpm_spec()
    station = StationState(
        station_id=1,
        latitude_deg=41.1579,
        longitude_deg=-8.6291,
        altitude_m=80.0,
        heading_deg=37.5,
        reference_time=datetime(2026, 12, 13, 12, 0, tzinfo=UTC),
    )
    empty = len(encode_cpm(Detections.empty(), station)[0])  # header and other containers
    rows: list[dict] = []
    for n in counts:
        dets = _detections(n, seed=n)
        [data] = encode_cpm(dets, station)
        assert len(decode_cpm(data).detections) == n
        number = max(5, 1000 // n)
        enc_runs = _round_ms(lambda d=dets: encode_cpm(d, station), rounds, number)
        dec_runs = _round_ms(lambda b=data: decode_cpm(b), rounds, number)
        enc, dec = statistics.median(enc_runs), statistics.median(dec_runs)
        poc = {
            "numberOfPerceivedObjects": n,
            "perceivedObjects": perceived_objects(dets, 37.5).codes.to_values(),
        }
        poc_bytes = spec.encode("PerceivedObjectContainer", poc)
        a_enc = _median_ms(lambda p=poc: spec.encode("PerceivedObjectContainer", p), rounds, 1)
        a_dec = _median_ms(
            lambda b=poc_bytes: spec.decode("PerceivedObjectContainer", b), rounds, 1
        )
        rows.append(
            {
                "objects": n,
                "bytes": len(data),
                "bytes/object": round((len(data) - empty) / n, 1),
                "encode ms": enc,
                "decode ms": dec,
                "enc+dec ms": enc + dec,
                "enc+dec best ms": min(enc_runs) + min(dec_runs),
                "target ms": TARGET_MS if n == 100 else None,
                "asn1tools container enc ms": a_enc,
                "asn1tools container dec ms": a_dec,
            }
        )
    emit(
        "CPM codec (UPER): encode_cpm / decode_cpm, median (and best) of rounds",
        rows,
        json_out,
        extra={"compile_ms": compile_ms, "target": "100 objects: encode + decode < 5 ms"},
    )
    print(f"compiling the ASN.1 modules (once per process): {compile_ms:.0f} ms")
    row = next((r for r in rows if r["objects"] == 100), None)
    if row is not None:
        verdict = "meets" if row["enc+dec ms"] < TARGET_MS else "misses"
        total = row["enc+dec ms"]
        print(f"100 objects: {total:.2f} ms encode + decode, {verdict} the {TARGET_MS} ms target")
    return rows
