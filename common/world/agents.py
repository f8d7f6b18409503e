"""The ten nuScenes detection classes as the world's agents: sizes, looks, motion, attributes.

Sizes. Each class's mean (w, l, h) is the class mean of nuScenes' training annotations as
mmdetection3d lists it for its nuScenes anchors (``configs/_base_/models/hv_pointpillars_fpn_nus.py``
and the SSN config for bus, motorcycle and construction vehicle; facts of the dataset). Their
spread is ours (nuScenes does not publish it): a log-normal factor per dimension with the relative
standard deviation of :attr:`ClassSpec.size_spread`, wider for the classes whose real members vary
most (trucks, trailers, buses, construction vehicles), clipped to +-2.5 sigma.

Motion. Speeds (m/s) are drawn per agent from the class's range: cars, trucks and buses at city
speeds along lanes, bicycles near the kerb, pedestrians on the sidewalks at walking pace, the rest
parked or static. A share of each moving class stands still (stopped or parked), so the devkit's
velocity error and the attributes mean something.

Attributes follow the devkit's definitions (one per box for the classes that have them):
``vehicle.moving`` / ``vehicle.stopped`` / ``vehicle.parked``, ``cycle.with_rider`` /
``cycle.without_rider``, ``pedestrian.moving`` / ``pedestrian.standing``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.perception.detections import CLASS_NAMES


@dataclass(frozen=True)
class ClassSpec:
    """What the world knows about one detection class."""

    name: str  # detection class (common.perception.detections.CLASS_NAMES)
    category: str  # nuScenes category the annotation carries
    mean_wlh: tuple[float, float, float]
    size_spread: float  # relative standard deviation of each dimension
    speed: tuple[float, float]  # m/s range of a moving agent
    moving_share: float  # share of agents that move
    palette: tuple[tuple[int, int, int], ...]  # body colours (RGB)
    where: str  # "lane", "kerb", "sidewalk", "roadside"


CLASSES: dict[str, ClassSpec] = {
    "car": ClassSpec(
        "car",
        "vehicle.car",
        (1.95017717, 4.60718145, 1.72270761),
        0.08,
        (4.0, 11.0),
        0.6,
        (
            (200, 30, 30),
            (30, 60, 170),
            (230, 230, 230),
            (160, 165, 170),
            (25, 25, 30),
            (40, 120, 60),
            (210, 170, 40),
        ),
        "lane",
    ),
    "truck": ClassSpec(
        "truck",
        "vehicle.truck",
        (2.4560939, 6.73778078, 2.73004906),
        0.15,
        (3.0, 9.0),
        0.5,
        ((235, 235, 235), (200, 200, 190), (60, 90, 150), (150, 40, 40)),
        "lane",
    ),
    "bus": ClassSpec(
        "bus",
        "vehicle.bus.rigid",
        (2.94046906, 11.1885991, 3.47030982),
        0.08,
        (3.0, 8.0),
        0.6,
        ((230, 190, 20), (30, 90, 190), (200, 40, 40)),
        "lane",
    ),
    "trailer": ClassSpec(
        "trailer",
        "vehicle.trailer",
        (2.87427237, 12.01320693, 3.81509561),
        0.15,
        (0.0, 0.0),
        0.0,
        ((210, 100, 30), (40, 110, 170), (60, 140, 80), (150, 150, 155)),
        "kerb",
    ),
    "construction_vehicle": ClassSpec(
        "construction_vehicle",
        "vehicle.construction",
        (2.73050468, 6.38352896, 3.13312415),
        0.15,
        (0.0, 0.0),
        0.0,
        ((245, 180, 20), (240, 120, 20)),
        "roadside",
    ),
    "pedestrian": ClassSpec(
        "pedestrian",
        "human.pedestrian.adult",
        (0.66344886, 0.7256437, 1.75748069),
        0.06,
        (0.8, 1.6),
        0.7,
        ((40, 40, 120), (120, 30, 30), (30, 100, 60), (90, 90, 90), (200, 150, 100), (20, 20, 20)),
        "sidewalk",
    ),
    "motorcycle": ClassSpec(
        "motorcycle",
        "vehicle.motorcycle",
        (0.76279481, 2.09973778, 1.44403034),
        0.08,
        (4.0, 10.0),
        0.6,
        ((20, 20, 20), (180, 20, 20), (30, 30, 160)),
        "lane",
    ),
    "bicycle": ClassSpec(
        "bicycle",
        "vehicle.bicycle",
        (0.60058911, 1.68452161, 1.27192197),
        0.06,
        (2.5, 5.5),
        0.5,
        ((20, 140, 200), (230, 230, 230), (20, 20, 20), (200, 30, 120)),
        "kerb",
    ),
    "traffic_cone": ClassSpec(
        "traffic_cone",
        "movable_object.trafficcone",
        (0.39694519, 0.40359262, 1.06232151),
        0.08,
        (0.0, 0.0),
        0.0,
        ((250, 110, 10),),
        "roadside",
    ),
    "barrier": ClassSpec(
        "barrier",
        "movable_object.barrier",
        (2.49008838, 0.48578221, 0.98297065),
        0.08,
        (0.0, 0.0),
        0.0,
        ((210, 210, 205), (220, 40, 30)),
        "roadside",
    ),
}
assert tuple(sorted(CLASSES)) == tuple(sorted(CLASS_NAMES))

MOVING_SPEED = 0.2  # m/s: nuScenes' attributes and BEVFormer's output rule use this threshold


def draw_size(spec: ClassSpec, rng: np.random.Generator) -> tuple[float, float, float]:
    """A (w, l, h) of the class: its mean times a clipped log-normal factor per dimension."""
    z = np.clip(rng.standard_normal(3), -2.5, 2.5)
    f = np.exp(z * spec.size_spread)
    # one shared factor for w and l keeps the proportions of a vehicle plausible
    f[0] = np.sqrt(f[0] * f[1]) if spec.name not in ("barrier",) else f[0]
    w, ln, h = (np.asarray(spec.mean_wlh) * f).tolist()
    return (round(w, 3), round(ln, 3), round(h, 3))


def attribute(name: str, speed: float, *, parked: bool = False, rider: bool = True) -> str:
    """The devkit attribute of a box of class ``name`` moving at ``speed`` m/s ("" for none)."""
    moving = speed > MOVING_SPEED
    if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        if moving:
            return "vehicle.moving"
        if name == "bus":  # a bus standing at the kerb is at a stop
            return "vehicle.stopped"
        return "vehicle.parked" if parked else "vehicle.stopped"
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if (moving or rider) else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY_LEVELS: tuple[tuple[str, float], ...] = (
    ("v0-40", 0.4),
    ("v40-60", 0.6),
    ("v60-80", 0.8),
    ("v80-100", 1.01),
)


def visibility_token(fraction: float) -> str:
    """nuScenes' visibility token ("1".."4") of a visible fraction in [0, 1]."""
    for i, (_, upper) in enumerate(VISIBILITY_LEVELS, start=1):
        if fraction < upper:
            return str(i)
    return "4"
