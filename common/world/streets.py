"""The city's static geometry as meshes: roads and junctions, lane markings, crosswalks, kerbs and
sidewalks, buildings with windows, trees, street lamps and traffic lights, and the ground.

Each street and each block is its own node, so the renderer's culling skips what a camera does
not see. Everything is drawn from the :class:`~common.world.city.City` and a seed.
"""

from __future__ import annotations

import itertools

import numpy as np

from common.world.city import JUNCTION, KERB, LANE, SIDEWALK, City, Path
from common.world.meshes import Mesh

ASPHALT = (0.24, 0.24, 0.25)
JUNCTION_ASPHALT = (0.27, 0.27, 0.28)
PAVEMENT = (0.62, 0.61, 0.58)
KERB_STONE = (0.72, 0.72, 0.7)
MARK_WHITE = (0.92, 0.92, 0.9)
MARK_YELLOW = (0.9, 0.75, 0.15)
GROUND = (0.36, 0.42, 0.27)
KERB_H = 0.15
BUILDING_COLOURS = (
    (0.75, 0.68, 0.58),
    (0.6, 0.55, 0.5),
    (0.78, 0.76, 0.72),
    (0.55, 0.6, 0.65),
    (0.7, 0.45, 0.38),
    (0.85, 0.8, 0.65),
    (0.45, 0.47, 0.5),
    (0.66, 0.7, 0.62),
)


def _coarse(path: Path, step: float = 2.0) -> Path:
    n = max(2, int(np.ceil(path.length / step)) + 1)
    return Path(path.at(np.linspace(0, path.length, n))[0])


def _dashes(path: Path, on: float, off: float) -> list[Path]:
    out, s = [], 1.0
    while s + on < path.length:
        out.append(Path(path.at(np.linspace(s, s + on, 3))[0]))
        s += on + off
    return out


def _line(m: Mesh, path: Path, width: float, colour, z: float = 0.012) -> None:
    m.ribbon(path.offset(width / 2).points, path.offset(-width / 2).points, z, colour)


def street_mesh(city: City, edge) -> Mesh:
    """Road surface, markings, crosswalks, kerbs and sidewalks of one street."""
    m = Mesh()
    road = _coarse(edge.road)
    m.ribbon(road.offset(KERB).points, road.offset(-KERB).points, 0.0, ASPHALT)
    for side in (-1, 1):
        _line(m, road.offset(side * 0.15), 0.12, MARK_YELLOW)
        for dash in _dashes(road.offset(side * LANE), 3.0, 6.0):
            _line(m, dash, 0.12, MARK_WHITE)
        _line(m, road.offset(side * (KERB - 0.35)), 0.15, MARK_WHITE)
        inner, outer = road.offset(side * KERB), road.offset(side * (KERB + SIDEWALK))
        if side > 0:
            m.ribbon(outer.points, inner.points, KERB_H, PAVEMENT)
            m.wall(inner.points, 0.0, KERB_H, KERB_STONE)
        else:
            m.ribbon(inner.points, outer.points, KERB_H, PAVEMENT)
            m.wall(inner.points[::-1], 0.0, KERB_H, KERB_STONE)
    # crosswalks and stop lines at both ends
    for s0, sign in ((0.0, 1.0), (road.length, -1.0)):
        pos, yaw = road.at(s0)
        fwd = np.array([np.cos(yaw), np.sin(yaw)]) * sign
        left = np.array([-fwd[1], fwd[0]])
        for y in np.arange(-KERB + 0.6, KERB - 0.3, 1.0):
            a = pos + fwd * 0.5 + left * y
            quad = [a, a + fwd * 3.0, a + fwd * 3.0 + left * 0.5, a + left * 0.5]
            m.ribbon(np.array([quad[3], quad[2]]), np.array([quad[0], quad[1]]), 0.012, MARK_WHITE)
        # a stop line across the lanes arriving here (right-hand traffic: the left of fwd)
        a = pos + fwd * 4.0
        b = a + left * (KERB - 0.3)
        m.ribbon(np.array([a + fwd * 0.4, b + fwd * 0.4]), np.array([a, b]), 0.012, MARK_WHITE)
    return m


def junction_mesh(city: City, node) -> Mesh:
    m = Mesh()
    x, y = city.node_xy(node)
    r = JUNCTION + 0.2
    m.ribbon(
        np.array([[x - r, y + r], [x + r, y + r]]),
        np.array([[x - r, y - r], [x + r, y - r]]),
        0.001,
        JUNCTION_ASPHALT,
    )
    for sx in (-1, 1):
        for sy in (-1, 1):  # corner sidewalks
            a, b = KERB, KERB + SIDEWALK + 0.3
            xs = sorted((x + sx * a, x + sx * (JUNCTION + 0.3)))
            ys = sorted((y + sy * a, y + sy * b))
            m.box(
                ((xs[0] + xs[1]) / 2, (ys[0] + ys[1]) / 2, KERB_H / 2),
                (xs[1] - xs[0], ys[1] - ys[0], KERB_H),
                PAVEMENT,
            )
            xs = sorted((x + sx * a, x + sx * b))
            ys = sorted((y + sy * a, y + sy * (JUNCTION + 0.3)))
            m.box(
                ((xs[0] + xs[1]) / 2, (ys[0] + ys[1]) / 2, KERB_H / 2),
                (xs[1] - xs[0], ys[1] - ys[0], KERB_H),
                PAVEMENT,
            )
    return m


def _tree(m: Mesh, xy, rng) -> None:
    h = rng.uniform(4.0, 7.0)
    m.cylinder((xy[0], xy[1], KERB_H), (0, 0, 1), 0.15, h * 0.55, (0.35, 0.25, 0.15), sides=6)
    g = rng.uniform(0.25, 0.4)
    m.sphere(
        (xy[0], xy[1], KERB_H + h * 0.7), h * 0.28, (0.2 * g / 0.3, g + 0.1, 0.12), rings=5, sides=8
    )


def _lamp(m: Mesh, xy, yaw_to_road: float) -> None:
    m.cylinder((xy[0], xy[1], KERB_H), (0, 0, 1), 0.08, 6.5, (0.3, 0.3, 0.32), sides=6)
    d = np.array([np.cos(yaw_to_road), np.sin(yaw_to_road), 0.0])
    m.cylinder((xy[0], xy[1], 6.5), d, 0.05, 1.6, (0.3, 0.3, 0.32), sides=5)
    tip = np.array([xy[0], xy[1], 6.45]) + 1.6 * d
    m.box(tip, (0.5, 0.25, 0.12), (0.9, 0.9, 0.8), yaw=yaw_to_road)


def furniture_mesh(city: City, edge, rng: np.random.Generator) -> Mesh:
    """Trees and street lamps along both sidewalks of a street."""
    m = Mesh()
    road = edge.road
    for side in (-1, 1):
        line = road.offset(side * (KERB + SIDEWALK - 0.6))
        s = rng.uniform(2, 8)
        while s < line.length - 2:
            pos, yaw = line.at(s)
            if rng.random() < 0.6:
                _tree(m, pos, rng)
            else:
                _lamp(m, pos, float(yaw) + side * -np.pi / 2)
            s += rng.uniform(12, 24)
    return m


def traffic_lights_mesh(city: City, node) -> Mesh:
    m = Mesh()
    x, y = city.node_xy(node)
    c = KERB + 0.8
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        px, py = x + sx * c, y + sy * c
        m.cylinder((px, py, KERB_H), (0, 0, 1), 0.09, 3.2, (0.2, 0.2, 0.2), sides=6)
        m.box((px, py, 3.6), (0.3, 0.3, 0.9), (0.1, 0.1, 0.1))
        for k, col in enumerate(((0.9, 0.1, 0.1), (0.9, 0.7, 0.1), (0.1, 0.8, 0.2))):
            m.box((px - sx * 0.16, py, 3.9 - k * 0.28), (0.02, 0.16, 0.16), col)
    return m


def _block_lots(lo, hi, rng):
    """Split a block's footprint into building lots along its longer side."""
    size = hi - lo
    axis = int(size[1] > size[0])
    n = max(1, int(size[axis] / rng.uniform(14, 26)))
    cuts = np.sort(rng.uniform(0.15, 0.85, n - 1)) if n > 1 else np.array([])
    edges = np.r_[0.0, cuts, 1.0] * size[axis] + lo[axis]
    for a, b in itertools.pairwise(edges):
        for half in (0, 1):  # two rows of lots, back to back
            l0, l1 = lo.copy(), hi.copy()
            l0[axis], l1[axis] = a + 0.8, b - 0.8
            mid = (lo[1 - axis] + hi[1 - axis]) / 2
            if half == 0:
                l1[1 - axis] = mid - 0.5
            else:
                l0[1 - axis] = mid + 0.5
            if np.all(l1 - l0 > 4):
                yield l0, l1


def block_mesh(city: City, i: int, j: int, rng: np.random.Generator) -> Mesh:
    """The buildings of block (i, j), set back from every street that can bow towards it."""
    m = Mesh()
    margin = KERB + SIDEWALK + 11.0  # 9 m of possible bow, 2 m of setback
    lo = np.array([city.xs[i] + margin, city.ys[j] + margin])
    hi = np.array([city.xs[i + 1] - margin, city.ys[j + 1] - margin])
    if np.any(hi - lo < 6):
        return m
    kind = rng.random()
    if kind < 0.12:  # a park
        m.ribbon(
            np.array([[lo[0], hi[1]], [hi[0], hi[1]]]),
            np.array([[lo[0], lo[1]], [hi[0], lo[1]]]),
            0.02,
            (0.3, 0.5, 0.25),
        )
        for _ in range(int(rng.integers(6, 14))):
            _tree(m, rng.uniform(lo, hi), rng)
        return m
    for l0, l1 in _block_lots(lo, hi, rng):
        h = float(rng.choice([rng.uniform(6, 14), rng.uniform(14, 40)], p=[0.6, 0.4]))
        col = BUILDING_COLOURS[int(rng.integers(len(BUILDING_COLOURS)))]
        centre = ((l0[0] + l1[0]) / 2, (l0[1] + l1[1]) / 2, h / 2)
        m.box(centre, (l1[0] - l0[0], l1[1] - l0[1], h), col, uv_scale=(3.2, 3.4))
        if rng.random() < 0.4:  # a rooftop box
            s = (l1 - l0) * rng.uniform(0.2, 0.4)
            m.box((centre[0], centre[1], h + 1.0), (s[0], s[1], 2.0), (0.5, 0.5, 0.5))
    return m


def facade_texture(size: int = 64) -> np.ndarray:
    """A window grid: light wall (1.0) with darker glass, margins at the edges (uv 0 is wall)."""
    img = np.ones((size, size, 3), np.float32)
    a, b = int(0.25 * size), int(0.75 * size)
    c, d = int(0.3 * size), int(0.8 * size)
    img[c:d, a:b] = (0.28, 0.32, 0.4)
    img[c : c + 2, a:b] = 0.55
    return (img * 255).astype(np.uint8)


def ground_mesh(city: City) -> Mesh:
    m = Mesh()
    x1, y1 = city.extent
    m.ribbon(
        np.array([[-200.0, y1 + 200], [x1 + 200, y1 + 200]]),
        np.array([[-200.0, -200.0], [x1 + 200, -200.0]]),
        -0.02,
        GROUND,
    )
    return m


def sky_mesh(top, horizon, radius: float = 900.0) -> Mesh:
    """A dome around the origin, coloured from the horizon up (drawn unlit, without fog)."""
    m = Mesh()
    rings, sides = 8, 24
    el = np.linspace(-0.15, np.pi / 2, rings + 1)
    az = np.linspace(0, 2 * np.pi, sides + 1)
    for i in range(rings):
        t = np.clip(el[i] / (np.pi / 2), 0, 1) ** 0.6
        col = tuple(float(h + (tp - h) * t) for h, tp in zip(horizon, top, strict=True))
        for k in range(sides):
            pts = []
            for e, a in (
                (el[i], az[k]),
                (el[i], az[k + 1]),
                (el[i + 1], az[k + 1]),
                (el[i + 1], az[k]),
            ):
                pts.append(
                    radius * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                )
            m.quad(pts[0], pts[3], pts[2], pts[1], col)  # facing inwards
    return m
