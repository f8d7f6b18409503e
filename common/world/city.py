"""The city: a street grid with curved blocks, lanes and the routes that agents drive or walk.

Everything is pure numpy and seeded, so a seed gives the same city on every machine.

- Streets run along x at ``ys`` and along y at ``xs`` (spacing 70-110 m); a share of the street
  segments bow out as circular arcs (a sagitta of 4-9 m), so roads curve as well as cross.
- A road has two lanes each way (3.5 m, right-hand traffic) between kerbs 7 m from its centre
  line, then a 3 m sidewalk. Intersections are squares :data:`JUNCTION` m from the node.
- Every path (a lane, a turn through an intersection, a sidewalk) is a :class:`Path`: a polyline
  resampled every :data:`STEP` m with its arc length, so straight and curved roads are one case.
- :meth:`City.route` chains lanes through intersections (straight, left or right) into one path
  of at least the asked length; the ego and every moving agent follow such routes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LANE = 3.5  # m, lane width
KERB = 7.0  # m from the centre line: two lanes each way
SIDEWALK = 3.0  # m
JUNCTION = 10.0  # m from a node to where its roads start
STEP = 0.5  # m between path points
ORIGIN = (300.0, 300.0)  # global position of the grid's first node (map coordinates stay positive)


@dataclass
class Path:
    """A polyline with its cumulative length: position and heading at any distance along it."""

    points: np.ndarray  # (N, 2)
    s: np.ndarray = field(init=False)  # (N,) cumulative length

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9]
        self.points = p[keep]
        d = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.r_[0.0, np.cumsum(d)]

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and headings (...) at distances ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        seg = self.points[i + 1] - self.points[i]
        seg_len = np.maximum(self.s[i + 1] - self.s[i], 1e-12)
        t = ((s - self.s[i]) / seg_len)[..., None]
        pos = self.points[i] + t * seg
        # heading from a smoothed tangent (two segments either side) so curves turn smoothly
        j0 = np.clip(i - 2, 0, len(self.points) - 1)
        j1 = np.clip(i + 3, 0, len(self.points) - 1)
        tan = self.points[j1] - self.points[j0]
        return pos, np.arctan2(tan[..., 1], tan[..., 0])

    def offset(self, d: float) -> Path:
        """The path ``d`` m to its left (negative: right)."""
        p = self.points
        tan = np.gradient(p, axis=0)
        tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
        normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
        return Path(p + d * normal)

    def reversed(self) -> Path:
        return Path(self.points[::-1].copy())

    def trimmed(self, start: float, end: float) -> Path:
        """The part between ``start`` m from the beginning and ``end`` m before the end."""
        s = np.arange(start, self.length - end, STEP)
        s = np.r_[s, self.length - end]
        return Path(self.at(s)[0])

    def then(self, other: Path) -> Path:
        return Path(np.concatenate([self.points, other.points]))


def _resample(points: np.ndarray) -> Path:
    path = Path(points)
    n = max(2, int(np.ceil(path.length / STEP)) + 1)
    return Path(path.at(np.linspace(0.0, path.length, n))[0])


def _arc(a: np.ndarray, b: np.ndarray, sagitta: float) -> np.ndarray:
    """Points of the circular arc from ``a`` to ``b`` bowing ``sagitta`` m to the left."""
    if abs(sagitta) < 1e-6:
        return np.stack([a, b])
    chord = b - a
    c = float(np.linalg.norm(chord))
    u = np.linspace(0.0, 1.0, max(8, int(c / 2)))
    # a parabola through the sagitta approximates the shallow arc closely; resampled below
    left = np.array([-chord[1], chord[0]]) / c
    return a + u[:, None] * chord + (4 * sagitta * u * (1 - u))[:, None] * left


def _bezier(p0, h0, p1, h1, n: int = 24) -> np.ndarray:
    """A cubic Bezier from ``p0`` heading ``h0`` to ``p1`` heading ``h1``."""
    d = float(np.linalg.norm(p1 - p0))
    k = 0.45 * d
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


@dataclass(frozen=True)
class Edge:
    """A street segment between two nodes; ``centre`` runs from node ``a`` to node ``b``."""

    a: tuple[int, int]
    b: tuple[int, int]
    centre: Path  # full length, node to node
    road: Path  # trimmed to the junctions


class City:
    """The street grid of one world (see the module doc)."""

    def __init__(self, seed: int, nodes: int = 7) -> None:
        rng = np.random.default_rng([seed, 17])
        self.xs = ORIGIN[0] + np.r_[0.0, np.cumsum(rng.uniform(70, 110, nodes - 1))]
        self.ys = ORIGIN[1] + np.r_[0.0, np.cumsum(rng.uniform(70, 110, nodes - 1))]
        self.nodes = [(i, j) for i in range(nodes) for j in range(nodes)]
        self.edges: dict[tuple[tuple[int, int], tuple[int, int]], Edge] = {}
        for i in range(nodes):
            for j in range(nodes):
                for di, dj in ((1, 0), (0, 1)):
                    if i + di < nodes and j + dj < nodes:
                        bow = rng.uniform(4, 9) * rng.choice([-1, 1]) if rng.random() < 0.3 else 0
                        self._add((i, j), (i + di, j + dj), bow)
        self.extent = (self.xs[-1] + ORIGIN[0], self.ys[-1] + ORIGIN[1])

    def node_xy(self, n: tuple[int, int]) -> np.ndarray:
        return np.array([self.xs[n[0]], self.ys[n[1]]])

    def _add(self, a, b, bow: float) -> None:
        centre = _resample(_arc(self.node_xy(a), self.node_xy(b), bow))
        edge = Edge(a, b, centre, centre.trimmed(JUNCTION, JUNCTION))
        self.edges[(a, b)] = edge

    def neighbours(self, n: tuple[int, int]) -> list[tuple[int, int]]:
        out = []
        for a, b in self.edges:
            if a == n:
                out.append(b)
            elif b == n:
                out.append(a)
        return sorted(out)

    def road(self, a, b) -> Path:
        """The trimmed centre line of the street from node ``a`` towards node ``b``."""
        if (a, b) in self.edges:
            return self.edges[(a, b)].road
        return self.edges[(b, a)].road.reversed()

    def lane(self, a, b, lane: int) -> Path:
        """Lane ``lane`` (0 inner, 1 outer) of the direction a -> b (right-hand traffic)."""
        return self.road(a, b).offset(-(lane + 0.5) * LANE)

    def sidewalk(self, a, b, side: int = -1) -> Path:
        """The middle of the sidewalk on the right (``side`` -1) or left (+1) of a -> b."""
        return self.road(a, b).offset(side * (KERB + SIDEWALK / 2))

    def route(
        self, rng: np.random.Generator, length: float, lane: int = 0, start=None
    ) -> tuple[Path, float]:
        """A lane route of at least ``length`` m from a random place (or ``start`` = (a, b, s)),
        turning at intersections; returns the path and the distance of the start along it."""
        if start is None:
            a, b = list(self.edges)[rng.integers(len(self.edges))]
            if rng.random() < 0.5:
                a, b = b, a
            s0 = float(rng.uniform(0.0, 0.8) * self.road(a, b).length)
        else:
            a, b, s0 = start
        path = self.lane(a, b, lane)
        total = path.length - s0
        while total < length:
            options = [n for n in self.neighbours(b) if n != a]
            if not options:
                options = [a]
            weights = np.array([3.0 if self._straight(a, b, n) else 1.0 for n in options])
            c = options[rng.choice(len(options), p=weights / weights.sum())]
            nxt = self.lane(b, c, lane)
            _, h0 = path.at(path.length)
            _, h1 = nxt.at(0.0)
            turn = _bezier(path.points[-1], float(h0), nxt.points[0], float(h1))
            path = path.then(_resample(turn)).then(nxt)
            total = path.length - s0
            a, b = b, c
        return _resample(path.points), s0

    def _straight(self, a, b, c) -> bool:
        d1 = np.array(b) - np.array(a)
        d2 = np.array(c) - np.array(b)
        return bool(np.all(d1 == d2))
