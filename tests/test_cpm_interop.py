"""Interoperability with the official ETSI modules in ../shared/etsi-asn1 (skips without them).

asn1tools mis-compiles two constraints of the CDD (see common/perception/cpm/spec.py); the official modules are
compiled with the same correction, otherwise asn1tools would not produce the standard's bytes from
them either. Everything else is the official text as published.
"""

from __future__ import annotations

from datetime import UTC, datetime

import asn1tools
import numpy as np
import pytest
from test_cpm import GOLDEN_HEX, random_dets

from asn1 import module_paths
from common.perception.cpm import StationState, cpm_spec, decode_cpm, encode_cpm
from common.perception.cpm.spec import compile_modules
from common.perception.detections import CLASS_NAMES, Detections


@pytest.fixture(scope="module")
def official_files(shared_dir):
    files = sorted((shared_dir / "etsi-asn1").glob("*.asn"))
    if not files:
        pytest.skip("no official modules in ../shared/etsi-asn1")
    return files


@pytest.fixture(scope="module")
def official(official_files):
    return compile_modules(official_files)


def station(**kw) -> StationState:
    args = dict(
        station_id=77,
        latitude_deg=48.1351253,
        longitude_deg=11.5819806,
        altitude_m=519.0,
        heading_deg=271.3,
        reference_time=datetime(2026, 12, 13, 11, 0, 0, tzinfo=UTC),
    )
    args.update(kw)
    return StationState(**args)


def test_our_modules_define_the_official_types(official_files):
    """Every type and value of ours has the official definition (names, fields, constraints...)."""
    ours = asn1tools.parse_files([str(p) for p in module_paths()], encoding="latin-1")
    theirs = asn1tools.parse_files([str(p) for p in official_files], encoding="latin-1")
    assert set(ours) == set(theirs)
    for module, body in ours.items():
        for kind in ("types", "values", "object-classes", "object-sets"):
            for name, definition in body.get(kind, {}).items():
                assert definition == theirs[module][kind][name], f"{module}.{name}"
    # the CPM modules are complete; the CDD holds exactly what they need
    for module in ours:
        if module != "ETSI-ITS-CDD":
            assert set(ours[module]["types"]) == set(theirs[module]["types"])
    assert 50 < len(ours["ETSI-ITS-CDD"]["types"]) < len(theirs["ETSI-ITS-CDD"]["types"])


def messages() -> list[bytes]:
    rng_dets = random_dets(60, seed=11)
    many = random_dets(300, seed=12)
    return [
        bytes.fromhex(GOLDEN_HEX),
        *encode_cpm(rng_dets, station()),
        *encode_cpm(many, station(altitude_m=None)),  # two segments
        *encode_cpm(rng_dets, station(heading_deg=0.0), max_bytes=700),
    ]


def test_our_bytes_decode_with_the_official_modules(official):
    ours = cpm_spec()
    for data in messages():
        outer = official.decode("CollectivePerceptionMessage", data)
        assert outer == ours.decode("CollectivePerceptionMessage", data)
        assert official.encode("CollectivePerceptionMessage", outer) == data
        for wrapped in outer["payload"]["cpmContainers"]:
            type_name = {1: "OriginatingVehicleContainer", 3: "SensorInformationContainer"}.get(
                wrapped["containerId"], "PerceivedObjectContainer"
            )
            inner = official.decode(type_name, wrapped["containerData"])
            assert inner == ours.decode(type_name, wrapped["containerData"])
            assert official.encode(type_name, inner) == wrapped["containerData"]
        assert decode_cpm(data).containers[5] == official.decode(
            "PerceivedObjectContainer", outer["payload"]["cpmContainers"][-1]["containerData"]
        )


def test_official_bytes_decode_with_ours(official):
    """A CPM built with the official modules, with components bevsplit never sends."""
    box = {
        "objectId": 5,
        "measurementDeltaTime": -20,
        "position": {
            "xCoordinate": {"value": 1000, "confidence": 30},  # 10 m East
            "yCoordinate": {"value": -500, "confidence": 30},
        },
        "velocity": (
            "polarVelocity",
            {
                "velocityMagnitude": {"speedValue": 200, "speedConfidence": 5},
                "velocityDirection": {"value": 900, "confidence": 10},  # 2 m/s North
            },
        ),
        "acceleration": (
            "cartesianAcceleration",
            {
                "xAcceleration": {"value": 3, "confidence": 10},
                "yAcceleration": {"value": -2, "confidence": 10},
            },
        ),
        "angles": {"zAngle": {"value": 1800, "confidence": 5}},  # pointing West
        "objectDimensionX": {"value": 45, "confidence": 3},
        "objectDimensionY": {"value": 18, "confidence": 3},
        "objectAge": 1500,
        "sensorIdList": [1, 2],
        "classification": [
            {"objectClass": ("vehicleSubClass", 7), "confidence": 60},  # lightTruck
            {"objectClass": ("vehicleSubClass", 5), "confidence": 30},
        ],
    }
    group = {
        "objectId": 6,
        "measurementDeltaTime": 0,
        "position": {
            "xCoordinate": {"value": 0, "confidence": 4096},
            "yCoordinate": {"value": 2000, "confidence": 4096},
        },
        "classification": [
            {"objectClass": ("groupSubClass", {"clusterCardinalitySize": 4}), "confidence": 90}
        ],
    }
    poc = official.encode(
        "PerceivedObjectContainer",
        {"numberOfPerceivedObjects": 2, "perceivedObjects": [box, group]},
    )
    ovc = official.encode(
        "OriginatingVehicleContainer", {"orientationAngle": {"value": 0, "confidence": 127}}
    )
    region = official.encode(
        "PerceptionRegionContainer",
        [
            {
                "measurementDeltaTime": 0,
                "perceptionRegionConfidence": 90,
                "perceptionRegionShape": ("circular", {"radius": 500}),
                "shadowingApplies": False,
            }
        ],
    )
    cpm = {
        "header": {"protocolVersion": 2, "messageId": 14, "stationId": 4242},
        "payload": {
            "managementContainer": {
                "referenceTime": 700000000000,
                "referencePosition": {
                    "latitude": 481351253,
                    "longitude": 115819806,
                    "positionConfidenceEllipse": {
                        "semiMajorConfidence": 100,
                        "semiMinorConfidence": 50,
                        "semiMajorOrientation": 0,
                    },
                    "altitude": {"altitudeValue": 51900, "altitudeConfidence": "alt-001-00"},
                },
                "messageRateRange": {
                    "messageRateMin": {"mantissa": 1, "exponent": 0},
                    "messageRateMax": {"mantissa": 10, "exponent": 0},
                },
            },
            "cpmContainers": [
                {"containerId": 1, "containerData": ovc},
                {"containerId": 4, "containerData": region},
                {"containerId": 5, "containerData": poc},
            ],
        },
    }
    data = official.encode("CollectivePerceptionMessage", cpm)
    out = decode_cpm(data)
    assert out.station.station_id == 4242 and out.heading_available
    assert out.station.altitude_m == pytest.approx(519.0)
    assert out.reference_time_its == 700000000000
    assert out.containers[4][0]["perceptionRegionShape"] == ("circular", {"radius": 500})
    assert out.objects == official.decode("PerceivedObjectContainer", poc)["perceivedObjects"]
    d = out.detections
    # heading 0 (North): ego x = North, ego y = West
    assert np.allclose(d.centers[0, :2], [-5.0, -10.0])
    assert np.allclose(d.velocity[0], [2.0, 0.0])
    assert np.isclose(d.yaw[0], np.pi / 2)  # West is +90 degrees (CCW) from North
    assert np.allclose(d.sizes[0, :2], [1.8, 4.5]) and np.isnan(d.sizes[0, 2])
    assert CLASS_NAMES[d.labels[0]] == "truck" and d.scores[0] == pytest.approx(0.6)
    assert CLASS_NAMES[d.labels[1]] == "pedestrian" and np.allclose(d.centers[1, :2], [20.0, 0.0])
    assert out.object_ids.tolist() == [5, 6]
    assert isinstance(d, Detections)
