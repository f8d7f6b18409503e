"""One scene of the world: the ego's drive and every agent's track, sampled at 2 Hz key frames.

A scene is drawn from ``(world seed, scene index)`` alone, so scenes can be made in any order and
in any process. Positions are global (x East, y North, metres); an agent's box has its centre at
half its height above the ground and its heading along its length.

Per scene: the ego follows a lane route at 3-11 m/s (a fifth of the scenes stop for a while, as at
a light), its speed changing smoothly; agents of all ten classes are placed near its route (moving
ones on routes of their own, parked ones at the kerb, pedestrians on the sidewalks, construction
sites with barriers and cones closing an outer lane); any agent whose box would overlap the ego's
or an earlier agent's at some key frame is left out (oriented-box separation at each key frame),
so nothing drives through anything. Lighting (sun direction and colour, ambient, sky) varies per
scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.world.agents import CLASSES, attribute, draw_size
from common.world.city import KERB, LANE, SIDEWALK, City, Path

MAX_SCENES = 7999  # scene-2001 .. scene-9999
SAMPLE_DT_US = 500_000  # 2 Hz key frames, as nuScenes
EGO_SIZE = (1.9, 4.6, 1.7)  # w, l, h of the ego car (not rendered: the cameras sit on it)
EGO_CENTRE_AHEAD = 1.3  # m from the ego origin (rear axle) to its box centre
EVAL_RANGE = {  # the devkit's class_range of detection_cvpr_2019 (m from the ego)
    "car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
    "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0,
}  # fmt: skip
ANNOTATION_RANGE = 65.0  # m: agents farther from the ego are not annotated in that sample
T0_US = 1_700_000_000_000_000  # the first scene's first key frame (UNIX us)
SCENE_GAP_US = 3_600_000_000  # scenes are an hour apart


@dataclass(frozen=True)
class Lighting:
    sun_azimuth: float  # rad, from East counter-clockwise
    sun_elevation: float  # rad
    sun_rgb: tuple[float, float, float]
    ambient: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]


@dataclass(frozen=True)
class Agent:
    """One annotated object and its track over the scene's key frames."""

    index: int
    name: str  # detection class
    category: str
    size: tuple[float, float, float]  # w, l, h
    colour: tuple[int, int, int]
    xy: np.ndarray  # (T, 2) centre
    yaw: np.ndarray  # (T,)
    speed: np.ndarray  # (T,) m/s
    parked: bool
    rider: bool  # cycles: ridden (drawn with a rider)

    def attribute(self, k: int) -> str:
        return attribute(self.name, float(self.speed[k]), parked=self.parked, rider=self.rider)

    def centre(self, k: int) -> np.ndarray:
        return np.array([self.xy[k, 0], self.xy[k, 1], self.size[2] / 2])


@dataclass(frozen=True)
class Scene:
    index: int
    name: str
    timestamps_us: np.ndarray  # (T,)
    ego_xy: np.ndarray  # (T, 2) ego origin (rear axle)
    ego_yaw: np.ndarray  # (T,)
    ego_path: Path
    ego_s: tuple[float, float, float, float]  # s0, v cruise, stop start, stop length (s)
    agents: tuple[Agent, ...]
    lighting: Lighting

    @property
    def num_samples(self) -> int:
        return len(self.timestamps_us)

    def ego_state(self, t_us) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ego position, yaw and speed at any times (UNIX us) of the scene (for the CAN bus)."""
        t = (np.asarray(t_us, dtype=np.float64) - self.timestamps_us[0]) * 1e-6
        s, v = _ego_distance(t, *self.ego_s[1:])
        pos, yaw = self.ego_path.at(self.ego_s[0] + s)
        return pos, yaw, v

    def visible_agents(self, k: int) -> list[Agent]:
        """Agents within :data:`ANNOTATION_RANGE` of the ego at key frame ``k``."""
        e = self.ego_xy[k]
        return [a for a in self.agents if np.hypot(*(a.xy[k] - e)) <= ANNOTATION_RANGE]


def scene_name(index: int) -> str:
    # nuScenes' CAN-bus reader takes only names "scene-" + four digits and keys its blacklists by
    # them; nuScenes' own scenes end at scene-1110, so from scene-2001 on no name is nuScenes' and
    # none is blacklisted
    if not 0 <= index < MAX_SCENES:
        raise ValueError(f"scene index {index} outside 0..{MAX_SCENES - 1}")
    return f"scene-{2001 + index:04d}"


def _ego_distance(t, v: float, stop_at: float, stop_len: float, ramp: float = 3.0):
    """Distance and speed at times ``t`` of a drive at ``v`` that slows to a stop at ``stop_at``
    for ``stop_len`` s (ramps of ``ramp`` s; no stop when ``stop_len`` is 0)."""
    t = np.asarray(t, dtype=np.float64)
    if stop_len <= 0:
        return v * t, np.full_like(t, v)
    # speed profile: v, cosine ramp down, 0, cosine ramp up, v; distance by exact integration
    a0, a1, a2, a3 = (
        stop_at,
        stop_at + ramp,
        stop_at + ramp + stop_len,
        stop_at + 2 * ramp + stop_len,
    )

    def dist(x):
        x = np.asarray(x, dtype=np.float64)
        d = v * np.minimum(x, a0)
        u = np.clip(x - a0, 0.0, ramp)
        d = d + v * (u / 2 + ramp / (2 * np.pi) * np.sin(np.pi * u / ramp))
        w = np.clip(x - a2, 0.0, ramp)
        d = d + v * (w / 2 - ramp / (2 * np.pi) * np.sin(np.pi * w / ramp))
        return d + v * np.clip(x - a3, 0.0, None)

    speed = np.where(
        t < a0,
        v,
        np.where(
            t < a1,
            v * (1 + np.cos(np.pi * (t - a0) / ramp)) / 2,
            np.where(
                t < a2, 0.0, np.where(t < a3, v * (1 - np.cos(np.pi * (t - a2) / ramp)) / 2, v)
            ),
        ),
    )
    return dist(t), speed


def _lighting(rng: np.random.Generator) -> Lighting:
    elev = float(rng.uniform(np.radians(12), np.radians(70)))
    warm = float(np.clip(1.2 - elev / np.radians(45), 0.0, 1.0))  # low sun is warmer
    sun = (1.0, 0.95 - 0.15 * warm, 0.85 - 0.35 * warm)
    overcast = rng.random() < 0.3
    strength = float(rng.uniform(0.35, 0.55) if overcast else rng.uniform(0.7, 1.0))
    ambient = float(rng.uniform(0.45, 0.6) if overcast else rng.uniform(0.3, 0.45))
    top = (0.55, 0.6, 0.65) if overcast else (0.25 + 0.2 * warm, 0.45, 0.85 - 0.2 * warm)
    horizon = (
        (0.8, 0.8, 0.82) if overcast else (0.85, 0.75 + 0.1 * (1 - warm), 0.65 + 0.2 * (1 - warm))
    )
    return Lighting(
        float(rng.uniform(0, 2 * np.pi)),
        elev,
        tuple(c * strength for c in sun),
        ambient,
        top,
        horizon,
    )


def _corners(xy: np.ndarray, yaw: np.ndarray, w: float, ln: float) -> np.ndarray:
    """(T, 4, 2) footprint corners of a box track."""
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = np.stack([c, s], -1) * (ln / 2)
    left = np.stack([-s, c], -1) * (w / 2)
    return np.stack([xy + fwd + left, xy - fwd + left, xy - fwd - left, xy + fwd - left], 1)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per key frame, whether two (T, 4, 2) footprints overlap (separating axis test)."""
    sep = np.zeros(a.shape[0], dtype=bool)
    for poly in (a, b):
        for i in range(2):  # a rectangle has two axis directions
            edge = poly[:, i + 1] - poly[:, i]
            axis = np.stack([-edge[:, 1], edge[:, 0]], -1)
            pa = np.einsum("tkd,td->tk", a, axis)
            pb = np.einsum("tkd,td->tk", b, axis)
            sep |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    return ~sep


@dataclass
class _Track:
    name: str
    size: tuple[float, float, float]
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    parked: bool = False
    rider: bool = True


class _SceneMaker:
    def __init__(self, city: City, seed: int, index: int, samples: int) -> None:
        self.city = city
        self.rng = np.random.default_rng([seed, 101, index])
        self.index = index
        self.samples = samples
        self.t = np.arange(samples) * (SAMPLE_DT_US * 1e-6)
        self.duration = float(self.t[-1]) if samples > 1 else 0.0

    # the ego ---------------------------------------------------------------------------------
    def ego(self):
        rng = self.rng
        v = float(rng.uniform(3.0, 11.0))
        stop_len = float(rng.uniform(3.0, 8.0)) if rng.random() < 0.2 else 0.0
        stop_at = float(rng.uniform(0.2, 0.5) * self.duration)
        lane = int(rng.integers(2))
        path, s0 = self.city.route(rng, v * self.duration + 60.0, lane=lane)
        s, speed = _ego_distance(self.t, v, stop_at, stop_len)
        pos, yaw = path.at(s0 + s)
        return path, (s0, v, stop_at, stop_len), pos, yaw, speed, lane

    # agents ----------------------------------------------------------------------------------
    def _near_edges(self, ego_xy: np.ndarray, radius: float):
        out = []
        for (a, b), e in self.city.edges.items():
            pts = e.road.points[::8]
            d = np.min(np.linalg.norm(pts[:, None] - ego_xy[None, ::4], axis=-1))
            if d < radius:
                out.append((a, b))
        return out

    def _mover(self, name: str, edges, lane: int, offset: float = 0.0) -> _Track:
        rng = self.rng
        spec = CLASSES[name]
        size = draw_size(spec, rng)
        a, b = edges[rng.integers(len(edges))]
        if rng.random() < 0.5:
            a, b = b, a
        v = float(rng.uniform(*spec.speed))
        road_len = self.city.road(a, b).length
        path, s0 = self.city.route(
            rng, v * self.duration + 5.0, lane=lane, start=(a, b, rng.uniform(0, 0.9) * road_len)
        )
        if offset:
            path = path.offset(offset)
        pos, yaw = path.at(s0 + v * self.t)
        return _Track(name, size, pos, yaw, np.full(self.samples, v))

    def _static(self, name: str, xy, yaw, parked=True, rider=False) -> _Track:
        size = draw_size(CLASSES[name], self.rng)
        xy = np.broadcast_to(np.asarray(xy, dtype=np.float64), (self.samples, 2)).copy()
        yaw = np.full(self.samples, float(yaw))
        return _Track(name, size, xy, yaw, np.zeros(self.samples), parked, rider)

    def _along(self, edges, offset: float):
        """A random place ``offset`` m left of a random street direction, and its heading."""
        rng = self.rng
        a, b = edges[rng.integers(len(edges))]
        if rng.random() < 0.5:
            a, b = b, a
        road = self.city.road(a, b)
        s = float(rng.uniform(0.05, 0.95) * road.length)
        pos, yaw = road.offset(offset).at(s)
        return (a, b, s), pos, float(yaw)

    def _walker(self, edges) -> _Track:
        rng = self.rng
        spec = CLASSES["pedestrian"]
        (a, b, s), _, _ = self._along(edges, 0.0)
        side = -1 if rng.random() < 0.5 else 1
        lateral = side * (KERB + rng.uniform(0.6, SIDEWALK - 0.6))
        walk = self.city.road(a, b).offset(lateral)
        if rng.random() < spec.moving_share:
            v = float(rng.uniform(*spec.speed)) * (1 if rng.random() < 0.5 else -1)
            ss = np.clip(s + v * self.t, 0.0, walk.length)
            pos, yaw = walk.at(ss)
            if v < 0:
                yaw = yaw + np.pi
            speed = np.abs(np.gradient(ss, self.t)) if self.samples > 1 else np.zeros(1)
            return _Track("pedestrian", draw_size(spec, rng), pos, yaw, speed)
        pos, _ = walk.at(s)
        return self._static("pedestrian", pos, rng.uniform(-np.pi, np.pi), parked=False)

    def _site(self, edges) -> list[_Track]:
        """A construction site closing an outer lane: a machine inside barriers and cones."""
        rng = self.rng
        (a, b, s), _, _ = self._along(edges, 0.0)
        road = self.city.road(a, b)
        length = float(rng.uniform(14, 26))
        s = min(s, road.length - length - 1)
        if s < 1:
            return []
        out = []
        cones = road.offset(-(LANE - 0.2))  # just inside the inner lane, along the closed one
        for d in np.arange(1.5, length - 1.4, 3.0):
            pos, yaw = cones.at(s + d)
            out.append(self._static("traffic_cone", pos, yaw + rng.normal(0, 0.2)))
        for d in (-0.5, length + 0.5):  # a barrier's long side is its width: across the lane
            pos, yaw = road.offset(-(1.5 * LANE)).at(s + d)
            out.append(self._static("barrier", pos, yaw + rng.normal(0, 0.05)))
        machine = self._static("construction_vehicle", (0.0, 0.0), 0.0)
        pos, yaw = road.offset(-(KERB - 0.3 - machine.size[0] / 2)).at(s + length / 2)
        machine.xy[:] = pos
        machine.yaw[:] = yaw + rng.choice([0, np.pi])
        out.append(machine)
        return out

    def _in_view(self, name: str, ego, space: _Occupancy) -> _Track | None:
        """A parked or standing agent of class ``name`` at the kerb 5-45 m ahead of the ego at a
        random key frame, away from junctions (None when no spot is free of junctions)."""
        rng = self.rng
        path, (s0, v, stop_at, stop_len), lane = ego
        spec = CLASSES[name]
        lane_off = (lane + 0.5) * LANE  # the road's centre line is this far left of the ego's lane
        w = spec.mean_wlh[0]
        lateral = {
            "pedestrian": KERB + 1.5,
            "bicycle": KERB + SIDEWALK - 0.6,
            "traffic_cone": KERB - 0.5,
            "barrier": KERB - 0.5,
        }.get(name, KERB - 0.3 - w / 2)
        nodes = np.array([self.city.node_xy(n) for n in self.city.nodes])
        for attempt in range(80):
            k = int(rng.integers(self.samples))
            s_k = s0 + _ego_distance(self.t[k : k + 1], v, stop_at, stop_len)[0][0]
            # small things within their evaluation range (30-40 m), vehicles spread further
            d = float(
                rng.uniform(5.0, 25.0) if w < 1.0 or name == "barrier" else rng.uniform(6.0, 45.0)
            )
            side = -1.0 if rng.random() < 0.75 else 1.0
            if lane == 1 and name not in ("pedestrian", "bicycle"):
                side = 1.0  # the ego drives along the right kerb: park across the road
            off = -(lateral - lane_off) if side < 0 else lateral + lane_off
            pos, yaw = path.offset(off).at(s_k + d)
            # away from junctions; closer to them once the first 40 tries found no free spot
            if np.min(np.linalg.norm(nodes - pos, axis=1)) < (14.0 if attempt < 40 else 3.0):
                continue
            if name == "barrier":
                yaw = yaw + np.pi / 2
            elif name in ("pedestrian", "traffic_cone"):
                yaw = yaw + rng.uniform(-np.pi, np.pi)
            elif side > 0 or rng.random() < 0.3:
                yaw = yaw + np.pi  # parked facing the other way
            tr = self._static(name, pos, float(yaw), parked=name != "pedestrian")
            if space.take(tr):
                return tr
        return None

    def agents(self, ego_xy: np.ndarray, ego_yaw: np.ndarray, ego) -> list[_Track]:
        rng = self.rng
        near = self._near_edges(ego_xy, 45.0) or list(self.city.edges)
        # one agent of every class where the ego's cameras will see it, so every scene has all ten
        space = _Occupancy(ego_xy, ego_yaw)
        seen = [t for n in CLASSES if (t := self._in_view(n, ego, space)) is not None]
        tracks: list[_Track] = []
        counts = {
            "car": int(rng.integers(22, 40)),
            "truck": int(rng.integers(2, 6)),
            "bus": int(rng.integers(1, 4)),
            "motorcycle": int(rng.integers(2, 5)),
            "bicycle": int(rng.integers(2, 6)),
        }
        for name, n in counts.items():
            spec = CLASSES[name]
            for _ in range(n):
                if rng.random() < spec.moving_share:
                    if name == "bicycle":
                        tracks.append(self._mover(name, near, 1, offset=-1.2))
                    else:
                        tracks.append(self._mover(name, near, int(rng.integers(2))))
                    tracks[-1].rider = True
                else:
                    kerb = KERB - 0.3 - 0.5 * CLASSES[name].mean_wlh[0]
                    if name == "bicycle" and rng.random() < 0.6:
                        kerb = KERB + SIDEWALK - 0.6  # parked on the sidewalk
                    _, pos, yaw = self._along(near, -kerb)
                    parked = self._static(name, pos, yaw, parked=True, rider=False)
                    tracks.append(parked)
        for _ in range(int(rng.integers(14, 30))):
            tracks.append(self._walker(near))
        for _ in range(int(rng.integers(1, 3))):
            _, pos, yaw = self._along(near, -(KERB - 1.6))
            tracks.append(self._static("trailer", pos, yaw))
        for _ in range(int(rng.integers(1, 3))):
            tracks.extend(self._site(near))
        for _ in range(int(rng.integers(2, 7))):  # barriers and cones at the kerb
            name = "barrier" if rng.random() < 0.5 else "traffic_cone"
            _, pos, yaw = self._along(near, -(KERB - 0.5))
            yaw = yaw + np.pi / 2 if name == "barrier" else rng.normal()  # long side along the kerb
            tracks.append(self._static(name, pos, yaw))
        return seen + [tr for tr in tracks if space.take(tr)]

    def _prune(self, tracks: list[_Track], ego_xy, ego_yaw) -> list[_Track]:
        space = _Occupancy(ego_xy, ego_yaw)
        return [tr for tr in tracks if space.take(tr)]


class _Occupancy:
    """The footprints taken so far over all key frames (the ego's first, with a margin)."""

    def __init__(self, ego_xy, ego_yaw) -> None:
        fwd = np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], -1) * EGO_CENTRE_AHEAD
        w, ln = EGO_SIZE[0] + 1.0, EGO_SIZE[1] + 2.0
        self.corners = [_corners(ego_xy + fwd, ego_yaw, w, ln)]
        self.centres = [ego_xy + fwd]
        self.radii = [0.5 * np.hypot(w, ln)]

    def take(self, tr: _Track) -> bool:
        """Take ``tr``'s footprint if it overlaps nothing taken; whether it did."""
        w, ln = tr.size[0] + 0.3, tr.size[1] + 0.3
        corners = _corners(tr.xy, tr.yaw, w, ln)
        r = 0.5 * np.hypot(w, ln)
        for c, ce, rr in zip(self.corners, self.centres, self.radii, strict=True):
            near = np.linalg.norm(tr.xy - ce, axis=-1) < r + rr
            if near.any() and _overlap(corners[near], c[near]).any():
                return False
        self.corners.append(corners)
        self.centres.append(tr.xy)
        self.radii.append(r)
        return True


def make_scene(city: City, seed: int, index: int, samples: int) -> Scene:
    """Scene ``index`` of the world of ``seed``: ``samples`` key frames 0.5 s apart."""
    if samples < 1:
        raise ValueError(f"a scene needs at least one sample, got {samples}")
    m = _SceneMaker(city, seed, index, samples)
    path, ego_s, ego_xy, ego_yaw, _, lane = m.ego()
    lighting = _lighting(m.rng)
    tracks = m.agents(ego_xy, ego_yaw, (path, ego_s, lane))
    agents = []
    for i, tr in enumerate(tracks):
        spec = CLASSES[tr.name]
        colour = spec.palette[int(m.rng.integers(len(spec.palette)))]
        agents.append(
            Agent(
                i,
                tr.name,
                spec.category,
                tr.size,
                colour,
                tr.xy,
                tr.yaw,
                tr.speed,
                tr.parked,
                tr.rider,
            )
        )
    t0 = T0_US + index * SCENE_GAP_US
    return Scene(
        index=index,
        name=scene_name(index),
        timestamps_us=t0 + np.arange(samples, dtype=np.int64) * SAMPLE_DT_US,
        ego_xy=ego_xy,
        ego_yaw=ego_yaw,
        ego_path=path,
        ego_s=ego_s,
        agents=tuple(agents),
        lighting=lighting,
    )
