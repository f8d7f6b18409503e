"""The rendered world: nuScenes tables the devkit reads, ground truth that is right, determinism,
and one-line errors. One small world is rendered per test session (module fixture)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("panda3d")
pytest.importorskip("nuscenes")

from common.world.build import WorldOptions, render_world, splits
from common.world.city import City
from common.world.rig import CAMERAS, intrinsic_for
from common.world.scene import make_scene
from common.world.visibility import (
    box_corners,
    global_to_camera,
    mask_rect,
    project_box,
    rect_iou,
)

ROOT = Path(__file__).resolve().parent.parent
BEVSPLIT = [sys.executable, "-m", "bevsplit.cli"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "root"
    render_world(
        WorldOptions(
            out=out, scenes=5, samples_per_scene=8, seed=11, image_size=(126, 224), workers=2
        )
    )
    return out


def _gt_results(nusc, split: str, shift: float = 0.0) -> dict:
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.splits import get_scenes_of_split

    scenes = set(get_scenes_of_split(split, nusc))
    attrs = {a["token"]: a["name"] for a in nusc.attribute}
    out = {}
    for s in nusc.sample:
        if nusc.get("scene", s["scene_token"])["name"] not in scenes:
            continue
        boxes = []
        for tok in s["anns"]:
            a = nusc.get("sample_annotation", tok)
            if a["num_lidar_pts"] + a["num_radar_pts"] == 0:
                continue  # the evaluation drops these from the ground truth: not detectable
            v = nusc.box_velocity(tok)[:2]
            t = list(a["translation"])
            t[0] += shift
            boxes.append(
                {
                    "sample_token": s["token"],
                    "translation": t,
                    "size": a["size"],
                    "rotation": a["rotation"],
                    "velocity": [0.0, 0.0] if np.isnan(v).any() else list(v),
                    "detection_name": category_to_detection_name(a["category_name"]),
                    "detection_score": 1.0,
                    "attribute_name": attrs[a["attribute_tokens"][0]]
                    if a["attribute_tokens"]
                    else "",
                }
            )
        out[s["token"]] = boxes
    return out


def _evaluate(nusc, split, results, tmp: Path):
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    path = tmp / "results.json"
    meta = {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    path.write_text(json.dumps({"meta": meta, "results": results}))
    metrics, _ = DetectionEval(
        nusc, config_factory("detection_cvpr_2019"), str(path), split, str(tmp), verbose=False
    ).evaluate()
    return metrics


def test_the_devkit_reads_the_world_and_the_ground_truth_scores_nds_1(world, tmp_path):
    from nuscenes import NuScenes

    nusc = NuScenes("v1.0-world", str(world), verbose=False)
    assert len(nusc.scene) == 5 and len(nusc.sample) == 40
    names = Counter(
        nusc.get("sample_annotation", t)["category_name"] for s in nusc.sample for t in s["anns"]
    )
    assert len(names) == 10  # all ten detection classes
    metrics = _evaluate(nusc, "world_train", _gt_results(nusc, "world_train"), tmp_path)
    assert metrics.nd_score == pytest.approx(1.0)
    assert metrics.mean_ap == pytest.approx(1.0)
    shifted = _evaluate(nusc, "world_train", _gt_results(nusc, "world_train", 1.5), tmp_path)
    assert shifted.tp_errors["trans_err"] == pytest.approx(1.5, abs=1e-6)


def test_the_world_has_what_the_devkit_needs(world):
    from nuscenes import NuScenes

    nusc = NuScenes("v1.0-world", str(world), verbose=False)
    split = json.loads((world / "v1.0-world" / "splits.json").read_text())
    assert split == splits([s["name"] for s in nusc.scene])
    for s in nusc.sample[:5]:
        for cam in (c.channel for c in CAMERAS):
            sd = nusc.get("sample_data", s["data"][cam])
            assert (world / sd["filename"]).is_file()
            assert (sd["width"], sd["height"]) == (224, 126)
    vis = Counter(a["visibility_token"] for a in nusc.sample_annotation)
    assert set(vis) <= {"1", "2", "3", "4"} and len(vis) >= 3
    assert any(a["num_lidar_pts"] == 0 for a in nusc.sample_annotation)  # hidden boxes stay hidden
    attrs = {a["token"]: a["name"] for a in nusc.attribute}
    for a in nusc.sample_annotation:
        if a["category_name"] in ("movable_object.barrier", "movable_object.trafficcone"):
            assert a["attribute_tokens"] == []
        else:
            assert len(a["attribute_tokens"]) == 1
            assert attrs[a["attribute_tokens"][0]].split(".")[0] in (
                "vehicle",
                "cycle",
                "pedestrian",
            )
    moving = [nusc.box_velocity(a["token"]) for a in nusc.sample_annotation[:400]]
    speeds = np.array([np.hypot(*v[:2]) for v in moving if not np.isnan(v).any()])
    assert (speeds > 1.0).sum() > 10 and (speeds < 0.1).sum() > 10  # moving and standing agents
    can = json.loads((world / "can_bus" / f"{nusc.scene[0]['name']}_pose.json").read_text())
    assert len(can) > 100 and {
        "utime",
        "pos",
        "orientation",
        "vel",
        "accel",
        "rotation_rate",
    } <= set(can[0])


def test_the_nuscenes_source_reads_the_world(world):
    from common.datasets.nuscenes import NuScenesSource

    src = NuScenesSource(world, config="test", max_frames=3)
    frame = next(iter(src))
    assert frame.inputs.images.shape == (6, 3, 64, 96)
    assert frame.can_bus_source == "can_bus"


def test_same_seed_same_files_whatever_the_workers(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    render_world(
        WorldOptions(out=a, scenes=2, samples_per_scene=3, seed=5, image_size=(64, 112), workers=1)
    )
    render_world(
        WorldOptions(out=b, scenes=2, samples_per_scene=3, seed=5, image_size=(64, 112), workers=2)
    )
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    diff = [
        str(f)
        for f in files
        if (a / f).read_bytes() != (b / f).read_bytes() and f.name != "world.json"
    ]
    assert diff == []
    c = tmp_path / "c"
    render_world(
        WorldOptions(out=c, scenes=2, samples_per_scene=3, seed=6, image_size=(64, 112), workers=1)
    )
    assert (a / "v1.0-world" / "sample_annotation.json").read_bytes() != (
        c / "v1.0-world" / "sample_annotation.json"
    ).read_bytes()


def test_unoccluded_boxes_fit_their_masks():
    """For agents that nothing covers (the city hidden, no other agent's box in the way), the
    projected box hull's bounding rectangle and the mask's have IoU >= 0.9. Agents closer than
    10 m are left out: there the box's top and bottom corners spread apart in perspective wider
    than any shape that is not itself a box (a cycle's wheels meet the ground inside its box's
    bottom corners). Every class is held to 0.9, the pedestrians and cycles too."""
    from common.world.render import Renderer

    size = (252, 448)
    city = City(2)
    r = Renderer(city, size)
    r.show_city(False)
    checked = Counter()
    ious, names = [], []
    for index in range(6):
        scene = make_scene(city, 2, index, 6)
        r.set_scene(scene)
        for k in range(6):
            frame = r.render(k)
            for c in range(6):
                g2c = global_to_camera(scene.ego_xy[k], scene.ego_yaw[k], c)
                kk = intrinsic_for(CAMERAS[c], size)
                rects = {}
                for a in scene.agents:
                    _area, rect, inside = project_box(
                        box_corners(a.centre(k), a.size, float(a.yaw[k])), g2c, kk, size
                    )
                    if rect is not None:
                        rects[a.index] = (rect, inside)
                for i, (rect, inside) in rects.items():
                    others = [o for j, (o, _) in rects.items() if j != i]
                    depth = (g2c[:3, :3] @ scene.agents[i].centre(k) + g2c[:3, 3])[2]
                    if not inside or depth < 10 or (rect[2] - rect[0]) * (rect[3] - rect[1]) < 300:
                        continue
                    if any(rect_iou(rect, o) > 0 for o in others):
                        continue
                    mr = mask_rect(frame.masks[c], i)
                    assert mr is not None
                    ious.append(rect_iou(rect, mr))
                    checked[scene.agents[i].name] += 1
                    names.append(scene.agents[i].name)
    r.close()
    assert len(ious) >= 20, checked
    assert {"pedestrian", "bicycle", "motorcycle"} <= set(checked), checked
    low = sorted(x for x in zip(ious, names, strict=True) if x[0] < 0.9)
    assert not low, (low, checked)


def test_bad_input_is_one_line(tmp_path, world):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run(*args):
        p = subprocess.run([*BEVSPLIT, *args], capture_output=True, text=True, env=env, timeout=120)
        return p.returncode, p.stderr.strip().splitlines()

    rc, err = run("world", "render", "--out", str(world))
    assert rc == 2 and len(err) == 1 and "--force" in err[0]
    rc, err = run("world", "render", "--out", str(tmp_path / "x"), "--image-size", "big")
    assert rc == 2 and len(err) == 1 and "--image-size" in err[0]
    rc, err = run("world", "render", "--out", str(tmp_path / "x"), "--scenes", "0")
    assert rc == 2 and len(err) == 1 and "--scenes" in err[0]
    rc, err = run(
        "world",
        "show",
        "--dataroot",
        str(world),
        "--sample",
        "999",
        "--out",
        str(tmp_path / "s.png"),
    )
    assert rc == 2 and len(err) == 1 and "--sample 999" in err[0]
    rc, err = run(
        "world", "show", "--dataroot", str(tmp_path / "missing"), "--out", str(tmp_path / "s.png")
    )
    assert rc == 2 and len(err) == 1 and "missing" in err[0]


def test_world_show_draws_the_ground_truth(world, tmp_path):
    from common.reports.frames import draw_dataroot_sample

    counts = draw_dataroot_sample(world, 2, tmp_path / "s.png")
    assert counts["gt"] >= 3
    assert (tmp_path / "s.png").stat().st_size > 20_000


@pytest.mark.live
def test_an_interrupted_render_leaves_no_dataroot(tmp_path):
    out = tmp_path / "w"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen(
        [*BEVSPLIT, "world", "render", "--out", str(out), "--scenes", "40", "--samples-per-scene", "40", "--workers", "1"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        # a shell's background jobs inherit SIGINT ignored; a terminal's Ctrl-C is not ignored
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob("w.partial-*/samples/CAM_FRONT/*.jpg")):
            assert time.monotonic() < deadline and p.poll() is None
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert not out.exists()
    assert not list(tmp_path.glob("w.partial-*"))
