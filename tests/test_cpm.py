"""CPM codec: conventions, round trip, out-of-range handling, segmentation, errors, golden bytes."""

from __future__ import annotations

import contextlib
import math
from datetime import UTC, datetime, timedelta

import asn1tools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asn1 import module_paths
from common.perception.cpm import (
    CpmDecodeError,
    CpmEncodeError,
    StationState,
    cpm_spec,
    decode_cpm,
    ego_to_enu,
    encode_cpm,
    enu_to_ego,
    merge_segments,
    timestamp_its,
    timestamp_its_to_datetime,
)
from common.perception.cpm.classes import CONE_MAX_FOOTPRINT_M
from common.perception.cpm.encoder import perceived_objects
from common.perception.cpm.timestamp import leap_seconds_since_2004
from common.perception.cpm.uper_objects import Unsupported, decode_container, encode_container
from common.perception.detections import CLASS_NAMES, Detections

T0 = datetime(2026, 6, 1, 12, 0, 0, 250000, tzinfo=UTC)
SETTINGS = settings(
    max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


def station(heading: float = 123.4, **kw) -> StationState:
    args = dict(
        station_id=1234567,
        latitude_deg=41.1579438,
        longitude_deg=-8.6291053,
        altitude_m=85.3,
        heading_deg=heading,
        reference_time=T0,
    )
    args.update(kw)
    return StationState(**args)


def dets(rows: list[list[float]], labels: list[int]) -> Detections:
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 10)
    return Detections(
        centers=a[:, 0:3],
        sizes=a[:, 3:6],
        yaw=a[:, 6],
        velocity=a[:, 7:9],
        scores=a[:, 9],
        labels=np.asarray(labels, dtype=np.int64),
    )


def random_dets(n: int, seed: int = 0) -> Detections:
    rng = np.random.default_rng(seed)
    return Detections(
        centers=rng.uniform(-50, 50, (n, 3)),
        sizes=rng.uniform(0.3, 12, (n, 3)),
        yaw=rng.uniform(-math.pi, math.pi, n),
        velocity=rng.uniform(-20, 20, (n, 2)),
        scores=rng.uniform(0, 1, n),
        labels=rng.integers(0, len(CLASS_NAMES), n),
    )


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.mod(a - b + math.pi, 2 * math.pi) - math.pi)


# ---------------------------------------------------------------- modules, time, frames


def test_module_files_ship_and_compile_once():
    names = [p.name for p in module_paths()]
    assert names[0] == "etsi_its_cdd.asn" and len(names) == 6
    assert cpm_spec() is cpm_spec()
    assert "CollectivePerceptionMessage" in cpm_spec().types


def test_vehicle_subclass_uses_the_x691_effective_constraint():
    # (unknown|passengerCar..tram|agricultural) -> 0..14, 4 bits. ObjectClass: ext bit 0, index 00,
    # then 5 = 0101: 0000101 + pad -> 0x0a. asn1tools alone would write 0 bits.
    assert cpm_spec().encode("ObjectClass", ("vehicleSubClass", 5)) == b"\x0a"
    assert cpm_spec().decode("ObjectClass", b"\x1c") == ("vehicleSubClass", 14)


def test_polygon_uses_the_components_size_constraint():
    # PolygonalShape.polygon is SIZE(3..16,...): 3 points encode as length 0 (4 bits, offset 3)
    point = {"xCoordinate": 0, "yCoordinate": 0}
    data = cpm_spec().encode("PolygonalShape", {"polygon": [point] * 3})
    assert data[0] >> 1 == 0  # 2 presence bits, ext bit, 4 length bits: all zero
    assert cpm_spec().decode("PolygonalShape", data)["polygon"] == [point] * 3
    # 2 points lie outside the extensible root SIZE(3..16): the extension bit is set
    data = cpm_spec().encode("PolygonalShape", {"polygon": [point] * 2})
    assert data[0] & 0b0010_0000


def test_timestamp_its_counts_leap_seconds():
    assert timestamp_its(datetime(2004, 1, 1, tzinfo=UTC)) == 0
    day = 86_400_000
    assert timestamp_its(datetime(2005, 12, 31, 23, 59, 59, tzinfo=UTC)) == 731 * day - 1000
    # 2005-12-31 had 23:59:60: the next midnight is 2 s after 23:59:59
    assert timestamp_its(datetime(2006, 1, 1, tzinfo=UTC)) == 731 * day + 1000
    # 2017-01-01: 4749 days and all five leap seconds
    assert timestamp_its(datetime(2017, 1, 1, tzinfo=UTC)) == 4749 * day + 5000
    assert leap_seconds_since_2004(datetime(2016, 12, 31, 23, 59, 59, tzinfo=UTC)) == 4
    assert leap_seconds_since_2004(datetime(2026, 12, 13, tzinfo=UTC)) == 5
    when = datetime(2026, 12, 13, 10, 0, 0, 123000, tzinfo=UTC)
    unix_ms = (when - datetime(1970, 1, 1, tzinfo=UTC)) // timedelta(milliseconds=1)
    assert timestamp_its(when) == unix_ms - 1_072_915_200_000 + 5000
    assert timestamp_its_to_datetime(timestamp_its(when)) == when
    # inside the leap second 2016-12-31T23:59:60 -> the next instant
    inside = timestamp_its(datetime(2017, 1, 1, tzinfo=UTC)) - 500
    assert timestamp_its_to_datetime(inside) == datetime(2017, 1, 1, tzinfo=UTC)
    with pytest.raises(ValueError, match="timezone-aware"):
        timestamp_its(datetime(2020, 1, 1))
    with pytest.raises(ValueError, match="before the ITS epoch"):
        timestamp_its(datetime(2003, 12, 31, tzinfo=UTC))


@given(st.integers(0, 4398046511103 // 100))
@SETTINGS
def test_timestamp_round_trip(ms):
    value = timestamp_its(datetime(2004, 1, 1, tzinfo=UTC) + timedelta(milliseconds=ms))
    assert timestamp_its(timestamp_its_to_datetime(value)) == value


def test_heading_convention():
    one, zero = np.array([1.0]), np.array([0.0])
    # heading 0 = North: ego x forward -> North, ego y (left) -> West
    assert np.allclose(ego_to_enu(one, zero, 0.0), ([0.0], [1.0]))
    assert np.allclose(ego_to_enu(zero, one, 0.0), ([-1.0], [0.0]))
    # heading 90 = East: forward -> East, left -> North
    assert np.allclose(ego_to_enu(one, zero, 90.0), ([1.0], [0.0]))
    assert np.allclose(ego_to_enu(zero, one, 90.0), ([0.0], [1.0]))
    # heading 180: forward -> South
    assert np.allclose(ego_to_enu(one, zero, 180.0), ([0.0], [-1.0]))
    e, n = ego_to_enu(np.array([3.0]), np.array([-2.0]), 37.0)
    assert np.allclose(enu_to_ego(e, n, 37.0), ([3.0], [-2.0]))


def test_encoded_object_is_east_north_up_and_zangle_ccw_from_east():
    box = dets([[10.0, 0.0, 1.0, 2.0, 4.0, 1.5, 0.0, 5.0, 0.0, 0.9]], [0])
    obj = decode_cpm(encode_cpm(box, station(heading=90.0))[0]).objects[0]
    assert obj["position"]["xCoordinate"]["value"] == 1000  # 10 m East
    assert obj["position"]["yCoordinate"]["value"] == 0
    assert obj["position"]["zCoordinate"]["value"] == 100
    assert obj["velocity"][1]["xVelocity"]["value"] == 500
    assert obj["angles"]["zAngle"]["value"] == 0  # heading East, box along ego x: along East
    assert obj["objectDimensionX"]["value"] == 40  # length along the box's heading
    assert obj["objectDimensionY"]["value"] == 20
    obj = decode_cpm(encode_cpm(box, station(heading=0.0))[0]).objects[0]
    assert obj["position"]["yCoordinate"]["value"] == 1000  # 10 m North
    assert obj["angles"]["zAngle"]["value"] == 900  # North is 90 degrees CCW from East


# ---------------------------------------------------------------- round trip

coord = st.floats(-900.0, 900.0)
in_range_box = st.tuples(
    coord,
    coord,
    st.floats(-1300.0, 1300.0),
    st.floats(0.01, 25.4),
    st.floats(0.01, 25.4),
    st.floats(0.01, 25.4),
    st.floats(-10.0, 10.0),
    st.floats(-115.0, 115.0),
    st.floats(-115.0, 115.0),
    st.floats(0.0, 1.0),
    st.integers(0, len(CLASS_NAMES) - 1),
)


@given(
    boxes=st.lists(in_range_box, max_size=40),
    heading=st.floats(0.0, 359.99),
    lat=st.floats(-90.0, 90.0),
    lon=st.floats(-179.9999999, 180.0),
)
@SETTINGS
def test_round_trip_within_resolution(boxes, heading, lat, lon):
    d = dets([list(b[:10]) for b in boxes], [b[10] for b in boxes])
    s = station(heading=heading, latitude_deg=lat, longitude_deg=lon)
    [data] = encode_cpm(d, s)
    out = decode_cpm(data)
    assert abs(out.station.latitude_deg - lat) <= 0.5e-7 + 1e-12
    assert abs(out.station.longitude_deg - lon) <= 0.5e-7 + 1e-12
    assert angle_diff(np.radians(out.station.heading_deg), np.radians(heading)) <= np.radians(0.05)
    assert out.station.reference_time == T0
    assert out.station.station_id == s.station_id
    r = out.detections
    assert len(r) == len(d) and out.object_ids.tolist() == list(range(len(d)))
    assert np.all(np.linalg.norm(r.centers[:, :2] - d.centers[:, :2], axis=1) <= 0.01)
    assert np.all(np.abs(r.centers[:, 2] - d.centers[:, 2]) <= 0.005 + 1e-9)
    assert np.all(np.abs(r.sizes - d.sizes) <= 0.1 + 1e-9)
    assert np.all(angle_diff(r.yaw, d.yaw) <= np.radians(0.1))
    assert np.all(np.linalg.norm(r.velocity - d.velocity, axis=1) <= 0.01)
    assert np.all(np.abs(r.scores - d.scores) <= 0.01 + 1e-9)
    cone, barrier = CLASS_NAMES.index("traffic_cone"), CLASS_NAMES.index("barrier")
    for i in range(len(d)):
        if d.labels[i] in (cone, barrier):  # one CDD class; told apart by footprint
            small = r.sizes[i, 0] <= CONE_MAX_FOOTPRINT_M and r.sizes[i, 1] <= CONE_MAX_FOOTPRINT_M
            assert r.labels[i] == (cone if small else barrier)
        else:
            assert r.labels[i] == d.labels[i]


def test_every_class_round_trips():
    rows = []
    for name in CLASS_NAMES:
        small = name == "traffic_cone"
        rows.append(
            [1.0, 2.0, 0.0, 0.4 if small else 2.0, 0.4 if small else 3.0, 1.0, 0, 0, 0, 0.5]
        )
    d = dets(rows, list(range(len(CLASS_NAMES))))
    out = decode_cpm(encode_cpm(d, station())[0])
    assert out.detections.labels.tolist() == list(range(len(CLASS_NAMES)))
    kinds = [o["classification"][0]["objectClass"][0] for o in out.objects]
    assert kinds.count("vehicleSubClass") == 5 and kinds.count("vruSubClass") == 3
    assert kinds.count("otherSubClass") == 2


extreme = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e300, -1e300, 1310.71, -1310.72, 163.82, -163.83, 25.45]),
)


@given(
    boxes=st.lists(st.tuples(*([extreme] * 10), st.integers(0, 9)), max_size=20),
    heading=st.floats(-360.0, 720.0),
)
@SETTINGS
def test_anything_the_model_outputs_encodes(boxes, heading):
    d = dets([list(b[:10]) for b in boxes], [b[10] for b in boxes])
    segments = encode_cpm(d, station(heading=heading))
    out = merge_segments([decode_cpm(s) for s in segments])
    placeable = [i for i in range(len(d)) if not np.isnan(d.centers[i, :2]).any()]
    assert out.object_ids.tolist() == placeable
    assert out.number_of_perceived_objects == min(len(d), 255)
    for obj, i in zip(out.objects, placeable, strict=True):
        pos = obj["position"]
        assert ("zCoordinate" in pos) == (not np.isnan(d.centers[i, 2]))
        for key, v in (("objectDimensionY", 0), ("objectDimensionX", 1), ("objectDimensionZ", 2)):
            size = d.sizes[i, v]
            code = obj[key]["value"]
            if np.isnan(size):
                assert code == 256
            else:  # nearest 0.1 m, at least 0.1 m, 255 = above 25.4 m
                assert code == int(np.clip(np.rint(np.clip(size, -1e6, 1e6) * 10), 1, 255))
        vel = obj["velocity"][1]
        if np.isnan(d.velocity[i]).any():
            assert vel["xVelocity"]["value"] == vel["yVelocity"]["value"] == 16383
        if not np.isfinite(d.yaw[i]):
            assert obj["angles"]["zAngle"]["value"] == 3601
        if np.abs(d.centers[i, :2]).max() >= 2000:
            codes = (pos["xCoordinate"]["value"], pos["yCoordinate"]["value"])
            assert any(c in (-131072, 131071) for c in codes)
        conf = obj["classification"][0]["confidence"]
        assert conf == 101 if np.isnan(d.scores[i]) else 1 <= conf <= 100


# ---------------------------------------------------------------- fast container codec


@given(boxes=st.lists(st.tuples(*([extreme] * 10), st.integers(0, 9)), max_size=30))
@SETTINGS
def test_fast_container_encoder_is_byte_identical_to_asn1tools(boxes):
    d = dets([list(b[:10]) for b in boxes], [b[10] for b in boxes])
    codes = perceived_objects(d, 42.0).codes
    value = {"numberOfPerceivedObjects": len(d), "perceivedObjects": codes.to_values()}
    reference = cpm_spec().encode("PerceivedObjectContainer", value)
    assert encode_container(codes, len(d)) == reference
    assert decode_container(reference) == cpm_spec().decode("PerceivedObjectContainer", reference)


component = st.fixed_dictionaries(
    {"value": st.integers(-131072, 131071), "confidence": st.integers(1, 4096)}
)
speed = st.fixed_dictionaries(
    {"value": st.integers(-16383, 16383), "confidence": st.integers(1, 127)}
)
angle = st.fixed_dictionaries({"value": st.integers(0, 3601), "confidence": st.integers(1, 127)})
dimension = st.fixed_dictionaries({"value": st.integers(1, 256), "confidence": st.integers(1, 32)})
object_class = st.one_of(
    st.tuples(st.just("vehicleSubClass"), st.sampled_from([0, 5, 6, 7, 8, 9, 10, 11, 14])),
    st.tuples(
        st.just("vruSubClass"),
        st.tuples(
            st.sampled_from(
                ["pedestrian", "bicyclistAndLightVruVehicle", "motorcyclist", "animal"]
            ),
            st.integers(0, 15),
        ),
    ),
    st.tuples(st.just("otherSubClass"), st.integers(0, 255)),
    st.tuples(st.just("groupSubClass"), st.just({"clusterCardinalitySize": 3})),
)
perceived_object = st.fixed_dictionaries(
    {
        "measurementDeltaTime": st.integers(-2048, 2047),
        "position": st.fixed_dictionaries(
            {"xCoordinate": component, "yCoordinate": component},
            optional={"zCoordinate": component},
        ),
    },
    optional={
        "objectId": st.integers(0, 65535),
        "velocity": st.one_of(
            st.tuples(
                st.just("cartesianVelocity"),
                st.fixed_dictionaries(
                    {"xVelocity": speed, "yVelocity": speed}, optional={"zVelocity": speed}
                ),
            ),
            st.tuples(
                st.just("polarVelocity"),
                st.fixed_dictionaries(
                    {
                        "velocityMagnitude": st.fixed_dictionaries(
                            {
                                "speedValue": st.integers(0, 16383),
                                "speedConfidence": st.integers(1, 127),
                            }
                        ),
                        "velocityDirection": angle,
                    }
                ),
            ),
        ),
        "angles": st.fixed_dictionaries(
            {"zAngle": angle}, optional={"yAngle": angle, "xAngle": angle}
        ),
        "objectDimensionZ": dimension,
        "objectDimensionY": dimension,
        "objectDimensionX": dimension,
        "objectAge": st.integers(0, 2047),
        "objectPerceptionQuality": st.integers(0, 15),
        "sensorIdList": st.lists(st.integers(0, 255), min_size=1, max_size=5),
        "classification": st.lists(
            st.fixed_dictionaries({"objectClass": object_class, "confidence": st.integers(1, 101)}),
            min_size=1,
            max_size=8,
        ),
    },
)


@given(st.lists(perceived_object, max_size=6), st.integers(0, 255))
@SETTINGS
def test_fast_container_decoder_agrees_with_asn1tools(objects, number):
    value = {"numberOfPerceivedObjects": number, "perceivedObjects": objects}
    data = cpm_spec().encode("PerceivedObjectContainer", value)
    expected = cpm_spec().decode("PerceivedObjectContainer", data)
    try:
        assert decode_container(data) == expected
    except Unsupported:
        assert any(
            o.get("velocity", ("",))[0] == "polarVelocity"
            or any(c["objectClass"][0] == "groupSubClass" for c in o.get("classification", []))
            for o in objects
        )


@pytest.mark.parametrize(
    ("field", "value"),
    [
        (("angles", "zAngle", "value"), 3602),
        (("angles", "zAngle", "confidence"), 128),
        (("velocity", 1, "xVelocity", "value"), 16384),
        (("velocity", 1, "yVelocity", "confidence"), 128),
        (("classification", 0, "confidence"), 102),
        (("classification", 0, "objectClass"), ("vehicleSubClass", 15)),
    ],
)
def test_both_container_decoders_reject_values_outside_the_constraints(field, value):
    codes = perceived_objects(random_dets(3, seed=2), 10.0).codes
    objects = codes.to_values()
    target = objects[1]
    for key in field[:-1]:
        target = target[key]
    target[field[-1]] = value
    poc = {"numberOfPerceivedObjects": 3, "perceivedObjects": objects}
    data = cpm_spec().encode("PerceivedObjectContainer", poc, check_constraints=False)
    with pytest.raises(asn1tools.Error):
        cpm_spec().decode("PerceivedObjectContainer", data, check_constraints=True)
    with pytest.raises(CpmDecodeError):
        decode_container(data)


# ---------------------------------------------------------------- ids, segmentation


def test_a_label_outside_the_classes_is_a_clear_error():
    d = dets([[1, 2, 0, 2, 4, 1.5, 0, 0, 0, 0.9]], [10])
    with pytest.raises(CpmEncodeError, match=r"label index 10 outside 0\.\.9"):
        encode_cpm(d, station())


def test_object_ids_are_kept_and_checked():
    d = random_dets(5)
    out = decode_cpm(encode_cpm(d, station(), object_ids=[9, 8, 7, 65535, 0])[0])
    assert out.object_ids.tolist() == [9, 8, 7, 65535, 0]
    with pytest.raises(CpmEncodeError, match="shape"):
        encode_cpm(d, station(), object_ids=[1, 2])
    with pytest.raises(CpmEncodeError, match=r"0\.\.65535"):
        encode_cpm(d, station(), object_ids=[1, 2, 3, 4, 65536])


def test_more_than_255_objects_are_segmented():
    d = random_dets(600, seed=3)
    segments = encode_cpm(d, station())
    decoded = [decode_cpm(s) for s in segments]
    assert [x.segment for x in decoded] == [(3, 1), (3, 2), (3, 3)]
    assert [len(x.objects) for x in decoded] == [255, 255, 90]
    assert 3 in decoded[0].containers and 3 not in decoded[1].containers
    assert all(1 in x.containers for x in decoded)  # heading in every segment
    merged = merge_segments(decoded[::-1])
    assert merged.object_ids.tolist() == list(range(600))
    assert np.allclose(merged.detections.centers, d.centers, atol=0.01)
    with pytest.raises(CpmDecodeError, match="repeated"):
        merge_segments([decoded[0], decoded[0]])


@pytest.mark.parametrize("max_bytes", [400, 1000, 1500])
def test_size_limit_is_respected(max_bytes):
    d = random_dets(100, seed=4)
    segments = encode_cpm(d, station(), max_bytes=max_bytes)
    assert len(segments) > 1 and all(len(s) <= max_bytes for s in segments)
    merged = merge_segments([decode_cpm(s) for s in segments])
    if len(merged.objects) == 100:
        assert merged.object_ids.tolist() == list(range(100))
    else:  # did not fit in 8 segments: the lowest scores were left out
        kept = set(merged.object_ids.tolist())
        dropped = [i for i in range(100) if i not in kept]
        assert len(segments) == 8
        assert d.scores[dropped].max() <= d.scores[sorted(kept)].min()


@given(n=st.integers(0, 400), max_bytes=st.integers(300, 4000), max_objects=st.integers(1, 255))
@settings(max_examples=25, deadline=None, derandomize=True)
def test_segmentation_properties(n, max_bytes, max_objects):
    d = random_dets(n, seed=n)
    segments = encode_cpm(d, station(), max_bytes=max_bytes, max_objects=max_objects)
    assert 1 <= len(segments) <= 8 and all(len(s) <= max_bytes for s in segments)
    decoded = [decode_cpm(s) for s in segments]
    assert all(len(x.objects) <= max_objects for x in decoded)
    if len(segments) > 1:
        assert [x.segment for x in decoded] == [
            (len(segments), i + 1) for i in range(len(segments))
        ]
    ids = merge_segments(decoded).object_ids.tolist()
    assert ids == sorted(ids)  # input order kept
    dropped = sorted(set(range(n)) - set(ids))
    if dropped:
        assert len(segments) == 8 and d.scores[dropped].max() <= d.scores[ids].min()


def test_segments_use_the_space():
    d = random_dets(100, seed=5)
    segments = encode_cpm(d, station(), max_bytes=1000)
    assert all(len(s) > 1000 - 40 for s in segments[:-1])  # an object is about 33 bytes


def test_too_small_size_limit_is_a_clear_error():
    with pytest.raises(CpmEncodeError, match="too small"):
        encode_cpm(random_dets(3), station(), max_bytes=100)
    with pytest.raises(CpmEncodeError, match="too small"):
        encode_cpm(Detections.empty(), station(), max_bytes=50)


def test_empty_detections_give_one_cpm():
    [data] = encode_cpm(Detections.empty(), station())
    out = decode_cpm(data)
    assert len(out.detections) == 0 and out.number_of_perceived_objects == 0


# ---------------------------------------------------------------- malformed input


def test_decoder_rejects_malformed_bytes():
    [good] = encode_cpm(random_dets(3), station())
    with pytest.raises(CpmDecodeError, match="empty"):
        decode_cpm(b"")
    with pytest.raises(CpmDecodeError, match="exceed"):
        decode_cpm(b"\x02\x0e" + bytes(70000))
    with pytest.raises(CpmDecodeError, match="messageId 2"):
        decode_cpm(b"\x02\x02" + good[2:])  # a CAM header
    with pytest.raises(CpmDecodeError, match="protocolVersion 1"):
        decode_cpm(b"\x01" + good[1:])
    for cut in range(1, len(good)):
        with pytest.raises(CpmDecodeError):
            decode_cpm(good[:cut])
    with pytest.raises(CpmDecodeError, match="expected bytes"):
        decode_cpm("020e")  # type: ignore[arg-type]


def test_decoder_rejects_a_vehicle_subclass_outside_the_value_set():
    [good] = encode_cpm(dets([[1, 2, 0, 2, 4, 1.5, 0, 0, 0, 0.9]], [0]), station())
    raw = cpm_spec().decode("CollectivePerceptionMessage", good)
    poc = cpm_spec().decode(
        "PerceivedObjectContainer", raw["payload"]["cpmContainers"][-1]["containerData"]
    )
    poc["perceivedObjects"][0]["classification"][0]["objectClass"] = ("vehicleSubClass", 2)
    raw["payload"]["cpmContainers"][-1]["containerData"] = cpm_spec().encode(
        "PerceivedObjectContainer", poc
    )
    with pytest.raises(CpmDecodeError, match="vehicleSubClass 2"):
        decode_cpm(cpm_spec().encode("CollectivePerceptionMessage", raw))


@given(st.binary(min_size=1, max_size=300))
@SETTINGS
def test_random_bytes_never_crash_the_decoder(data):
    with contextlib.suppress(CpmDecodeError):
        decode_cpm(data)


@given(st.integers(0, 10_000), st.integers(0, 7))
@SETTINGS
def test_bit_flips_never_crash_the_decoder(bit, _):
    [good] = encode_cpm(random_dets(4, seed=9), station())
    data = bytearray(good)
    data[(bit // 8) % len(data)] ^= 1 << (bit % 8)
    with contextlib.suppress(CpmDecodeError):
        decode_cpm(bytes(data))


# ---------------------------------------------------------------- golden message

GOLDEN_HEX = (
    "020e0012d6870292d14dda0a7168e9733128fc981900f0320d3f93100182690411702a011a0200b64010a021"
    "a020093ebfaa031a0200d8a236a041a02003947e0a051a02001a045ca061a02007189d4a3280c06d3a800460"
    "0301aafffbf89bfff00287ffd0abff3e0afc6a8fe0ef897cb7fa02d669d400550017fafbffe02b4fff80193f"
    "fe810ffa014fe284bf08fc1be0ff8040b669d5ffff0018293bffdfde3fff800a3ffe7ffff9ffffe330bf047c"
    "0fe07f50c04f00"
)


def golden_inputs() -> tuple[Detections, StationState]:
    d = Detections.from_records(
        [
            {"x": 12.34, "y": -3.21, "z": 0.8, "w": 1.9, "l": 4.6, "h": 1.5, "yaw": 0.25,
             "vx": 8.5, "vy": -0.4, "score": 0.87, "label": "car"},
            {"x": -6.5, "y": 4.0, "z": 1.0, "w": 0.7, "l": 0.8, "h": 1.75, "yaw": -1.2,
             "vx": 0.9, "vy": 1.1, "score": 0.55, "label": "pedestrian"},
            {"x": 25.0, "y": 10.0, "z": 0.4, "w": 0.4, "l": 0.4, "h": 0.9, "yaw": 0.0,
             "vx": 0.0, "vy": 0.0, "score": 0.31, "label": "traffic_cone"},
        ]
    )  # fmt: skip
    s = station(
        position_semi_major_m=0.5,
        position_semi_minor_m=0.3,
        position_semi_major_orientation_deg=10.0,
        altitude_confidence_m=1.0,
        heading_confidence_deg=0.5,
    )
    return d, s


def test_golden_message():
    d, s = golden_inputs()
    [data] = encode_cpm(d, s, object_ids=[17, 42, 65535])
    assert data.hex() == GOLDEN_HEX
    out = decode_cpm(bytes.fromhex(GOLDEN_HEX))
    assert out.object_ids.tolist() == [17, 42, 65535]
    assert out.station.altitude_m == pytest.approx(85.3)
    assert out.station.heading_confidence_deg == pytest.approx(0.5)
    assert out.station.position_semi_major_m == pytest.approx(0.5)
    assert [CLASS_NAMES[i] for i in out.detections.labels] == ["car", "pedestrian", "traffic_cone"]
