"""``bevsplit cpm encode|decode``."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from bevsplit.cpm_cli import app

runner = CliRunner()
BOXES = [
    {"x": 10.0, "y": 2.0, "z": 0.5, "w": 1.9, "l": 4.5, "h": 1.6, "yaw": 0.1, "vx": 5.0, "vy": 0.0,
     "score": 0.9, "label": "car"},
    {"x": -4.0, "y": -3.0, "z": 0.9, "w": 0.6, "l": 0.7, "h": 1.8, "yaw": 1.5, "vx": 0.5,
     "vy": 0.5, "score": 0.6, "label": "pedestrian"},
]  # fmt: skip
ARGS = ["--station-id", "7", "--lat", "41.1", "--lon", "-8.6", "--heading", "90"]


def encode(tmp_path, boxes, *extra):
    src = tmp_path / "dets.json"
    src.write_text(json.dumps(boxes))
    out = tmp_path / "msg.uper"
    result = runner.invoke(
        app, ["encode", "--detections", str(src), *ARGS, "--out", str(out), *extra]
    )
    return result, out


def test_encode_then_decode_json(tmp_path):
    result, out = encode(tmp_path, BOXES, "--alt", "12.5", "--time", "2026-12-13T10:00:00Z")
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:2] == b"\x02\x0e"
    result = runner.invoke(app, ["decode", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert doc["station"]["station_id"] == 7
    assert doc["station"]["altitude_m"] == pytest.approx(12.5)
    assert doc["station"]["reference_time"].startswith("2026-12-13T10:00:00")
    assert doc["message"]["header"] == {"protocolVersion": 2, "messageId": 14, "stationId": 7}
    assert [c["containerId"] for c in doc["message"]["payload"]["cpmContainers"]] == [1, 3, 5]
    objs = doc["perceived_objects"]
    assert len(objs) == 2
    # heading 90 (East): ego x = East, ego y = North
    raw = objs[0]["raw"]
    assert raw["position"]["xCoordinate"]["value"] == 1000
    assert raw["position"]["yCoordinate"]["value"] == 200
    assert raw["velocity"] == {
        "cartesianVelocity": {
            "xVelocity": {"value": 500, "confidence": 127},
            "yVelocity": {"value": 0, "confidence": 127},
        }
    }
    assert raw["classification"][0]["objectClass"] == {"vehicleSubClass": 5}
    for box, obj in zip(BOXES, objs, strict=True):
        ego = obj["ego"]
        assert ego["label"] == box["label"]
        for key in ("x", "y", "z", "vx", "vy"):
            assert ego[key] == pytest.approx(box[key], abs=0.01)
        for key in ("w", "l", "h"):
            assert ego[key] == pytest.approx(box[key], abs=0.1)


def test_decode_summary(tmp_path):
    _, out = encode(tmp_path, BOXES, "--time", "2026-12-13T10:00:00")
    result = runner.invoke(app, ["decode", str(out)])
    assert result.exit_code == 0, result.output
    assert "station 7" in result.output and "pedestrian" in result.output


def test_segments_are_written_to_numbered_files(tmp_path):
    boxes = [dict(BOXES[0], x=float(i)) for i in range(300)]
    result, out = encode(tmp_path, boxes)
    assert result.exit_code == 0, result.output
    assert out.exists() and (tmp_path / "msg.uper.2").exists()
    doc = json.loads(runner.invoke(app, ["decode", str(tmp_path / "msg.uper.2"), "--json"]).output)
    assert doc["segment"] == [2, 2] and len(doc["perceived_objects"]) == 45


@pytest.mark.parametrize(
    ("boxes", "message"),
    [
        ([dict(BOXES[0], label="tree")], "unknown label 'tree'"),
        ([{k: v for k, v in BOXES[0].items() if k != "yaw"}], "missing field 'yaw'"),
        ({"x": 1}, "expected a JSON list"),
    ],
)
def test_bad_detections_are_named(tmp_path, boxes, message):
    result, _ = encode(tmp_path, boxes)
    assert result.exit_code == 2
    assert message in result.output


def test_bad_station_and_malformed_file(tmp_path):
    src = tmp_path / "d.json"
    src.write_text("[]")
    result = runner.invoke(
        app,
        ["encode", "--detections", str(src), "--station-id", "1", "--lat", "95", "--lon", "0",
         "--heading", "0", "--out", str(tmp_path / "x.uper")],
    )  # fmt: skip
    assert result.exit_code == 2 and "latitude_deg" in result.output
    bad = tmp_path / "bad.uper"
    bad.write_bytes(b"\x02\x0e\xff")
    result = runner.invoke(app, ["decode", str(bad)])
    assert result.exit_code == 2 and "not a valid CollectivePerceptionMessage" in result.output
