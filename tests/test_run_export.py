"""A run exported for other tools (issue 28): MCAP for Foxglove, read back with the registry's
readers, and a Rerun recording.

The run folder is made here: a one-scene nuScenes dataroot (``tests/nuscenes_fixture.py``), and per
frame a telemetry line, an ``accuracy.jsonl`` line (the ground truth of the frame's sample, and the
boxes of a real CPM encoded from it) and the CPM's bytes in ``cpm.jsonl``, as a vehicle writes them
with ``--record``.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from common.datasets.accuracy import FrameBoxes, frame_line
from common.reports.run_content import CAMERA_CHANNELS, RunReader, cpm_line
from tests.nuscenes_fixture import make_nuscenes_dataroot

pytest.importorskip("mcap_protobuf", reason="the viz extra (pip install -e '.[viz]')")
pytest.importorskip("foxglove_schemas_protobuf", reason="the viz extra")

from bevsplit.cli import app
from common.reports.mcap_export import export_mcap

runner = CliRunner()
T0 = 1_800_000_000.0
CONFIGS = ("split=2,fp16", "split=1,fp32", "split=2,fp16", "split=3,fp8")
IMAGE_TOPICS = {f"/{c}/image_compressed" for c in CAMERA_CHANNELS}
CALIB_TOPICS = {f"/{c}/camera_info" for c in CAMERA_CHANNELS}
SCENE_TOPICS = {"/markers/cpm", "/markers/ground_truth", "/markers/perception_range"}


def _station(t: float):
    from common.perception.cpm.station import StationState

    return StationState(station_id=7, latitude_deg=1.3, longitude_deg=103.8, heading_deg=90.0,
                        reference_time=datetime.fromtimestamp(t, UTC))  # fmt: skip


def make_run(tmp_path: Path, frames: int = 4) -> tuple[Path, object]:
    """A run folder of ``frames`` frames over the fixture's three samples; and the fixture."""
    from common.datasets.ground_truth import ground_truth_with_attributes
    from common.datasets.nds import load_nuscenes
    from common.perception.cpm import decode_cpm
    from common.perception.cpm.encoder import encode_cpm

    info = make_nuscenes_dataroot(tmp_path / "root", num_samples=3)
    nusc = load_nuscenes(info.dataroot, info.version)
    run = tmp_path / "run"
    run.mkdir()
    tele, acc, cpm = [], [], []
    for i in range(frames):
        seq, t, config = 1000 + i, T0 + 0.5 * i, CONFIGS[i % len(CONFIGS)]
        token = info.sample_tokens[i % len(info.sample_tokens)]
        gt, attrs = ground_truth_with_attributes(nusc, token)
        segments = encode_cpm(gt, _station(t), max_objects=4)  # several segments per reply
        dets = [decode_cpm(s).detections for s in segments]
        merged = type(gt)(*(np.concatenate([getattr(d, f) for d in dets]) for f in
                            ("centers", "sizes", "yaw", "velocity", "scores", "labels")))  # fmt: skip
        violation = i == 2
        tele.append({
            "seq": seq, "capture_time": t, "config": config, "split": int(config[6]),
            "precision": config.split(",")[1], "e2e_ms": 80.0 + 15 * i, "lat_max_ms": 100.0,
            "violation": violation, "lost": False, "bw_estimate_mbps": 20.0 + i,
            "bw_true_mbps": None if i == 0 else 25.0, "nds_window": None if i < 2 else 0.5,
        })  # fmt: skip
        acc.append(frame_line(seq, t, config, not violation, True,
                              FrameBoxes(token, merged, gt, attrs)))  # fmt: skip
        cpm.append(cpm_line(seq, segments))
    for name, lines in (("telemetry.jsonl", tele), ("accuracy.jsonl", acc), ("cpm.jsonl", cpm)):
        (run / name).write_text("".join(json.dumps(x) + "\n" for x in lines))
    summary = {"lat_max_ms": 100.0, "settings": {"model": "test"}, "profile": "paper",
               "camera_frames": {"source": "world", "dataroot": str(info.dataroot)},
               "accuracy_vs_ground_truth": {"metric": "NDS against ground truth"}}  # fmt: skip
    (run / "summary.json").write_text(json.dumps(summary))
    return run, info


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("export"))


@pytest.fixture(scope="module")
def mcap_file(run_folder, tmp_path_factory) -> Path:
    run, _ = run_folder
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    export_mcap(RunReader(run), path)
    return path


def _telemetry(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "telemetry.jsonl").read_text().splitlines()]


def _json_types_ok(value, schema: dict) -> bool:
    """``value`` has the one type its key's schema names (Foxglove's JSON Schema reader takes one
    type name per key: no lists, no ``null``)."""
    names = {bool: "boolean", int: "number", float: "number", str: "string",
             list: "array", dict: "object"}  # fmt: skip
    assert isinstance(schema["type"], str) and schema["type"] != "null", schema
    allowed = {schema["type"], "number"} if schema["type"] == "integer" else {schema["type"]}
    return names[type(value)] in allowed


def _without_nulls(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in x.items() if v is not None} for x in lines]


def test_every_message_of_every_channel_decodes(run_folder, mcap_file):
    """Protobuf channels with mcap-protobuf-support's decoder, JSON channels against their JSON
    Schema, the CPM channel with the project's UPER decoder of the named ASN.1 module."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from common.perception.cpm import decode_cpm

    run, _ = run_folder
    frames = len(_telemetry(run))
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in topics.values()}
        assert set(topics) == {*IMAGE_TOPICS, *CALIB_TOPICS, *SCENE_TOPICS, "/tf", "/telemetry",
                               "/accuracy", "/cpm"}  # fmt: skip
        names = {t: s.name for t, s in schemas.items()}
        assert names["/CAM_FRONT/image_compressed"] == "foxglove.CompressedImage"
        assert names["/CAM_FRONT/camera_info"] == "foxglove.CameraCalibration"
        assert names["/tf"] == "foxglove.FrameTransforms"
        assert names["/markers/cpm"] == "foxglove.SceneUpdate"
        assert names["/cpm"] == "CPM-PDU-Descriptions.CollectivePerceptionMessage"
        assert topics["/cpm"].metadata["asn1_module"] == "CPM-PDU-Descriptions"
        counts = summary.statistics.channel_message_counts
        per_topic = {t: counts[c.id] for t, c in topics.items()}
        assert all(n == frames for t, n in per_topic.items() if t != "/cpm"), per_topic
        decoded: dict[str, list] = {}
        for _schema, channel, message, proto in reader.iter_decoded_messages(
            topics=[t for t, s in schemas.items() if s.encoding == "protobuf"]
        ):
            decoded.setdefault(channel.topic, []).append((message.log_time, proto))
        cpm_objects: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(topics=["/telemetry", "/accuracy",
                                                                     "/cpm"]):  # fmt: skip
            if schema.encoding == "jsonschema":
                doc, js = json.loads(message.data), json.loads(schema.data)
                assert all(_json_types_ok(v, js["properties"][k]) for k, v in doc.items()), doc
            else:
                assert schema.encoding == "asn1" and channel.message_encoding == "asn1-uper"
                assert b"CPM-PDU-Descriptions" in schema.data
                n = len(decode_cpm(message.data).objects)
                cpm_objects[message.log_time] = cpm_objects.get(message.log_time, 0) + n
    assert sum(len(v) for v in decoded.values()) == sum(
        n for t, n in per_topic.items() if schemas[t].encoding == "protobuf"
    )
    image = decoded["/CAM_FRONT/image_compressed"][0][1]
    assert (
        image.format == "jpeg" and image.data[:2] == b"\xff\xd8" and image.frame_id == "CAM_FRONT"
    )
    # the CPM's boxes on the scene channel are those of the CPM bytes of the same time
    cubes = {t: len(p.entities[0].cubes) for t, p in decoded["/markers/cpm"]}
    assert cubes == cpm_objects and all(n > 0 for n in cubes.values())
    assert per_topic["/cpm"] > frames  # several segments per reply, one message each


def test_reading_back_gives_the_telemetry(run_folder, mcap_file):
    """Same frames, configurations and latencies as telemetry.jsonl, at the capture times."""
    from mcap.reader import make_reader

    run, _ = run_folder
    with mcap_file.open("rb") as f:
        msgs = list(make_reader(f).iter_messages(topics=["/telemetry"]))
    lines = _telemetry(run)
    got = [json.loads(m.data) for _, _, m in msgs]
    assert got == _without_nulls(lines)  # a null (unknown) is an absent key
    assert [m.log_time for _, _, m in msgs] == [round(x["capture_time"] * 1e9) for x in lines]
    assert [x["config"] for x in got] == list(CONFIGS)
    assert [x.get("e2e_ms") for x in got] == [x["e2e_ms"] for x in lines]


def test_every_message_is_at_a_capture_time(run_folder, mcap_file):
    from mcap.reader import make_reader

    run, _ = run_folder
    stamps = {round(x["capture_time"] * 1e9) for x in _telemetry(run)}
    with mcap_file.open("rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages()]
    assert {m.log_time for m in msgs} == stamps
    assert all(m.publish_time == m.log_time for m in msgs)


def test_calibration_and_transforms_are_the_dataroot_s(run_folder, mcap_file):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    _, info = run_folder
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        calib = next(p for *_, p in reader.iter_decoded_messages(topics=["/CAM_FRONT/camera_info"]))
        tfs = [p for *_, p in reader.iter_decoded_messages(topics=["/tf"])]
    assert (calib.width, calib.height) == info.image_size
    np.testing.assert_allclose(np.reshape(calib.K, (3, 3)), info.intrinsic)
    first = {(t.parent_frame_id, t.child_frame_id): t for t in tfs[0].transforms}
    assert set(first) == {("world", "ego"), ("ego", "LIDAR_TOP"),
                          *(("ego", c) for c in CAMERA_CHANNELS)}  # fmt: skip
    ego = first[("world", "ego")].translation
    np.testing.assert_allclose([ego.x, ego.y, ego.z], info.lidar_poses[0].translation)
    cam = first[("ego", "CAM_FRONT")]
    np.testing.assert_allclose(
        [cam.rotation.w, cam.rotation.x, cam.rotation.y, cam.rotation.z],
        info.camera_calibs["CAM_FRONT"].rotation, atol=1e-9,
    )  # fmt: skip


def test_the_file_is_the_same_for_the_same_run(run_folder, tmp_path, mcap_file):
    run, _ = run_folder
    export_mcap(RunReader(run), tmp_path / "again.mcap")
    assert (tmp_path / "again.mcap").read_bytes() == mcap_file.read_bytes()


def test_a_run_whose_dataroot_is_gone_keeps_boxes_and_time_series(tmp_path):
    run, info = make_run(tmp_path, frames=2)
    shutil.rmtree(info.dataroot)
    stats = export_mcap(RunReader(run), tmp_path / "x.mcap")
    assert "not there any more" in (stats.images_note or "")
    assert not IMAGE_TOPICS & set(stats.messages) and "/tf" not in stats.messages
    assert stats.messages["/telemetry"] == 2 and stats.messages["/markers/cpm"] == 2


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory) -> Path:
    from bevsplit.simulation import run_simulation
    from bevsplit.simulation_settings import SimSettings

    out = tmp_path_factory.mktemp("sim") / "sim"
    run_simulation(SimSettings(duration_s=2.0, out=out))
    return out


def test_a_simulated_run_still_writes_its_time_series(simulated_run, tmp_path):
    from mcap.reader import make_reader

    stats = export_mcap(RunReader(simulated_run), tmp_path / "sim.mcap")
    assert set(stats.messages) == {"/telemetry"}
    assert "no accuracy.jsonl" in (stats.images_note or "")
    with (tmp_path / "sim.mcap").open("rb") as f:
        got = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    assert got == _without_nulls(_telemetry(simulated_run))


def test_report_mcap_on_a_run_without_images_says_so(simulated_run):
    result = runner.invoke(app, ["report", str(simulated_run), "--mcap"])
    assert result.exit_code == 0, result.output
    line = next(x for x in result.stdout.splitlines() if "run.mcap" in x)
    assert "time series only" in line
    assert (simulated_run / "run.mcap").is_file()


def test_simulate_record_mcap_writes_the_run(tmp_path):
    out = tmp_path / "sim"
    result = runner.invoke(app, ["simulate", "--duration", "2", "--out", str(out),
                                 "--record", "mcap"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert (out / "run.mcap").is_file() and "wrote " + str(out / "run.mcap") in result.stdout


# --------------------------------------------------------------------------------- bad input


def _one_line(args: list[str]) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_report_mcap_into_a_directory_is_one_line(tmp_path):
    run, _ = make_run(tmp_path, frames=1)
    (run / "run.mcap").mkdir()
    assert "is a directory" in _one_line(["report", str(run), "--mcap"])


def test_report_rerun_under_a_file_is_one_line(tmp_path):
    run, _ = make_run(tmp_path, frames=1)
    plain = tmp_path / "plain"
    plain.write_text("x")
    line = _one_line(["report", str(run), "--rerun", str(plain / "run.rrd")])
    assert "--rerun" in line and "is a file" in line
    assert not (run / "report.json").exists()  # said before the report


def test_simulate_record_to_an_unwritable_folder_is_one_line_before_the_run(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("x")
    line = _one_line(
        ["simulate", "--duration", "2", "--out", str(plain / "sim"), "--record", "mcap"]
    )
    assert "--record mcap" in line
    assert not (plain.parent / "sim").exists()


def test_record_without_the_packages_names_the_missing_one(tmp_path, monkeypatch):
    real = importlib.util.find_spec

    def find_spec(name, *a, **k):
        return None if name == "mcap_protobuf" else real(name, *a, **k)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    line = _one_line(
        ["simulate", "--duration", "2", "--out", str(tmp_path / "s"), "--record", "mcap"]
    )
    assert "mcap-protobuf-support" in line and ".[viz]" in line
    assert not (tmp_path / "s" / "telemetry.jsonl").exists()


def test_record_takes_known_formats_only(tmp_path):
    result = runner.invoke(app, ["simulate", "--out", str(tmp_path / "s"), "--record", "bag"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "--record" in result.stderr and "'bag' is not one of" in result.stderr


# --------------------------------------------------------------------------------- Rerun


rerun_sdk = pytest.mark.skipif(importlib.util.find_spec("rerun") is None, reason="the viz extra")


def _rerun_bin() -> str:
    import sys

    path = Path(sys.executable).parent / "rerun"
    return str(path) if path.is_file() else "rerun"


@rerun_sdk
@pytest.mark.live
def test_rerun_recording_loads_with_its_entities(run_folder, tmp_path):
    """``report --rerun``: the file verifies with the rerun CLI and holds the entity paths."""
    import subprocess

    run, _ = run_folder
    path = tmp_path / "run.rrd"
    result = runner.invoke(app, ["report", str(run), "--rerun", str(path)])
    assert result.exit_code == 0, result.output
    verify = subprocess.run([_rerun_bin(), "rrd", "verify", str(path)], capture_output=True,
                            text=True, timeout=120)  # fmt: skip
    assert verify.returncode == 0, verify.stderr[-2000:]
    printed = subprocess.run([_rerun_bin(), "rrd", "print", str(path)], capture_output=True,
                             text=True, timeout=120).stdout  # fmt: skip
    for entity in ("/world/ego", "/world/ego/CAM_FRONT/image", "/world/ego/cpm",
                   "/world/ego/ground_truth", "/adaptation/e2e_ms", "/adaptation/config",
                   "/telemetry", "/cpm"):  # fmt: skip
        assert entity in printed, entity


#: Where the web viewer test keeps its screenshot (the repository's test-output/, git-ignored).
TEST_OUTPUT = Path(__file__).resolve().parents[1] / "test-output"
#: Entity paths of the recording that the viewer's panels list once it has loaded the data.
SHOWN_ENTITIES = ("CAM_FRONT", "CAM_BACK_LEFT", "adaptation", "accuracy", "nds_window",
                  "bw_estimate_mbps", "lat_max_ms")  # fmt: skip
SERVE = """
import sys, time
from pathlib import Path
from common.reports.rerun_export import LiveViewer
from common.reports.run_content import RunReader
live = LiveViewer(RunReader(Path(sys.argv[1])), "rerun-web", web_port=int(sys.argv[2]),
                  grpc_port=int(sys.argv[3]))
print(live.poll(), live.url, flush=True)
while True:
    time.sleep(1)
"""


def _ocr(png: Path) -> str:
    import subprocess

    return subprocess.run(["tesseract", str(png), "-"], capture_output=True, text=True,
                          timeout=120).stdout  # fmt: skip


@rerun_sdk
@pytest.mark.live
@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (setup.sh)")
@pytest.mark.skipif(shutil.which("tesseract") is None, reason="needs tesseract-ocr (setup.sh)")
def test_the_web_viewer_shows_the_run_in_a_browser(run_folder, tmp_path):
    """``demo --viewer rerun-web``'s viewer (LiveViewer) streaming the run, opened in headless
    Chromium on 127.0.0.1 (WebGL on SwiftShader): the screenshot, read by OCR, lists the
    recording's entity paths. The screenshot is kept in test-output/rerun-web-viewer.png."""
    import os
    import subprocess
    import sys
    import time
    import urllib.request

    from bevsplit.demo import free_tcp_port
    from tests.headless_chromium import Chromium

    run, _ = run_folder
    web, grpc = free_tcp_port(), free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    server = subprocess.Popen([sys.executable, "-c", SERVE, str(run), str(web), str(grpc)],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              env=env)  # fmt: skip
    try:
        frames, url = server.stdout.readline().split()  # type: ignore[union-attr]
        assert int(frames) == len(_telemetry(run))
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).read(100)
                break
            except OSError:
                assert time.monotonic() < deadline, "the web viewer did not answer"
                time.sleep(0.5)
        TEST_OUTPUT.mkdir(exist_ok=True)
        png = TEST_OUTPUT / "rerun-web-viewer.png"
        png.unlink(missing_ok=True)
        browser = Chromium(tmp_path / "chromium-profile")
        try:
            browser.open(url)
            text, deadline = "", time.monotonic() + 180  # the viewer's wasm loads in real time
            while time.monotonic() < deadline:
                time.sleep(5)
                text = _ocr(browser.screenshot(png))
                if sum(e in text for e in SHOWN_ENTITIES) >= 4:
                    break
        finally:
            browser.close()
    finally:
        server.kill()
        server.wait(10)
    found = [e for e in SHOWN_ENTITIES if e in text]
    print(f"screenshot: {png}; entity paths read in it: {found}")
    assert len(found) >= 4, f"the viewer shows too few of the recording's entity paths: {found}"


def test_the_reader_follows_a_run_being_written(tmp_path):
    """``demo --viewer``: frames appear as their telemetry lines do, with their boxes and CPM."""
    run, info = make_run(tmp_path, frames=3)
    files = {n: (run / n).read_text().splitlines(keepends=True)
             for n in ("telemetry.jsonl", "accuracy.jsonl", "cpm.jsonl")}  # fmt: skip
    live = tmp_path / "live"
    live.mkdir()
    reader = RunReader(live, dataroot=info.dataroot, lat_max_ms=100.0)
    assert reader.poll() == []
    seen = []
    for i in range(3):
        for name in ("accuracy.jsonl", "cpm.jsonl", "telemetry.jsonl"):  # the vehicle's order
            with (live / name).open("a") as f:
                f.write(files[name][i])
        seen += reader.poll()
        assert len(seen) == i + 1
    assert [f.seq for f in seen] == [1000, 1001, 1002]
    assert all(len(f.cameras) == 6 and f.cpm and f.boxes is not None for f in seen)


def test_demo_viewer_bad_input_is_one_line_before_any_node(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "demo"
    line = _one_line(["demo", "--engine", "emulated", "--out", str(out), "--viewer", "rerun"])
    assert "needs a display" in line and "rerun-web" in line
    assert "--viewer" in _one_line(["demo", "--engine", "emulated", "--out", str(out),
                                    "--viewer", "vlc"])  # fmt: skip
    assert "--record" in _one_line(["demo", "--engine", "emulated", "--out", str(out),
                                    "--record", "bag"])  # fmt: skip
    assert not (out / "trace.csv").exists()  # nothing ran


def test_vehicle_record_to_an_unwritable_folder_is_one_line_before_the_node_starts(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("x")
    line = _one_line(["vehicle", "run", "--cloud", "udp://127.0.0.1:9", "--source", "noise",
                      "--frames", "1", "--out", str(plain / "v"), "--record", "mcap", "--insecure"])  # fmt: skip
    assert "--record mcap" in line and str(plain) in line


@pytest.mark.live
def test_a_demo_recorded_to_mcap_reads_back(tmp_path, monkeypatch):
    """``demo --record mcap`` (emulated engine, the paper's profile: no images, real CPM bytes):
    the vehicle's run.mcap read back with the registry's reader, its channels, schemas and counts
    against the telemetry."""
    from mcap.reader import make_reader

    from bevsplit.demo import demo_settings, run_demo
    from common.perception.cpm import decode_cpm

    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parents[1]))
    out = tmp_path / "demo"
    s = demo_settings(profile="paper", engine="emulated", duration_s=3.0, out=out, seed=3,
                      record="mcap")  # fmt: skip
    run_demo(s, say=lambda *_: None)
    lines = _telemetry(out)
    with (out / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        counts = {t: summary.statistics.channel_message_counts[c.id] for t, c in topics.items()}
        assert set(topics) == {"/telemetry", "/cpm"}
        assert summary.schemas[topics["/telemetry"].schema_id].name == "bevsplit.Telemetry"
        assert summary.schemas[topics["/cpm"].schema_id].name == (
            "CPM-PDU-Descriptions.CollectivePerceptionMessage"
        )
        got = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/telemetry"])]
        cpms = [m for _, _, m in reader.iter_messages(topics=["/cpm"])]
    assert got == lines and counts["/telemetry"] == len(lines) > 10
    with_cpm = [x for x in lines if x.get("cpm_segments")]
    assert counts["/cpm"] == sum(x["cpm_segments"] for x in with_cpm) > 0
    assert all(len(decode_cpm(m.data).objects) >= 0 for m in cpms)
