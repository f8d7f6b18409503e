"""Meshes of the world, built as vertex arrays for Panda3D: boxes, prisms, cylinders, cones,
spheres and ribbons along paths, each with normals and a vertex colour.

A :class:`Mesh` collects triangles; :meth:`Mesh.node` turns them into one Panda3D ``GeomNode``.
Shapes are built in the caller's local frame (x forward, y left, z up).
"""

from __future__ import annotations

import numpy as np

Colour = tuple[float, float, float]


def rgb(c) -> Colour:
    """0-255 RGB -> 0-1 floats."""
    return (c[0] / 255.0, c[1] / 255.0, c[2] / 255.0)


class Mesh:
    """Triangles with per-vertex position, normal, colour and texture coordinate."""

    def __init__(self) -> None:
        self.pos: list[np.ndarray] = []
        self.nrm: list[np.ndarray] = []
        self.col: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []

    @property
    def empty(self) -> bool:
        return not self.pos

    def triangles(self, p: np.ndarray, n: np.ndarray, colour: Colour, uv=None) -> None:
        """(K*3, 3) vertices of K triangles, with normals (K*3, 3)."""
        self.pos.append(np.asarray(p, np.float32))
        self.nrm.append(np.asarray(n, np.float32))
        self.col.append(np.tile(np.array([*colour, 1.0], np.float32), (len(p), 1)))
        self.uv.append(
            np.zeros((len(p), 2), np.float32) if uv is None else np.asarray(uv, np.float32)
        )

    def quad(self, a, b, c, d, colour: Colour, uv=None) -> None:
        """A planar quad a-b-c-d (counter-clockwise seen from its front)."""
        a, b, c, d = (np.asarray(v, np.float64) for v in (a, b, c, d))
        n = np.cross(b - a, c - a)
        n = n / max(np.linalg.norm(n), 1e-12)
        uvs = None if uv is None else np.asarray(uv)[[0, 1, 2, 0, 2, 3]]
        self.triangles(np.stack([a, b, c, a, c, d]), np.tile(n, (6, 1)), colour, uvs)

    def box(self, centre, size, colour: Colour, yaw: float = 0.0, uv_scale=None) -> None:
        """An axis box (length x, width y, height z) centred at ``centre``, turned by ``yaw``."""
        ln, w, h = (s / 2 for s in size)
        c = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1]], np.float64)
        lo = c * [ln, w, h]
        hi = lo * [1, 1, -1]
        r = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        lo = lo @ r.T + centre
        hi = hi @ r.T + centre
        faces = [(hi[0], hi[1], hi[2], hi[3]), (lo[3], lo[2], lo[1], lo[0])]
        for i in range(4):
            j = (i + 1) % 4
            faces.append((lo[j], lo[i], hi[i], hi[j]))
        for k, f in enumerate(faces):
            uv = None
            if uv_scale is not None and k >= 2:
                side = size[1] if k % 2 == 0 else size[0]
                u, v = side / uv_scale[0], size[2] / uv_scale[1]
                uv = [(0, 0), (u, 0), (u, v), (0, v)]
            self.quad(*f, colour, uv)

    def prism(self, outline: np.ndarray, z0: float, z1: float, colour: Colour) -> None:
        """A vertical prism over a convex counter-clockwise (N, 2) outline."""
        o = np.asarray(outline, np.float64)
        top = np.c_[o, np.full(len(o), z1)]
        bot = np.c_[o, np.full(len(o), z0)]
        for i in range(1, len(o) - 1):
            self.triangles(
                np.stack([top[0], top[i], top[i + 1]]), np.tile([0, 0, 1], (3, 1)), colour
            )
        for i in range(len(o)):
            j = (i + 1) % len(o)
            self.quad(bot[i], bot[j], top[j], top[i], colour)

    def cylinder(
        self,
        base,
        axis,
        radius: float,
        length: float,
        colour: Colour,
        sides: int = 10,
        top_radius: float | None = None,
    ) -> None:
        """A (truncated) cone or cylinder from ``base`` along unit ``axis``."""
        base = np.asarray(base, np.float64)
        a = np.asarray(axis, np.float64)
        a = a / np.linalg.norm(a)
        u = np.cross(a, [0, 0, 1] if abs(a[2]) < 0.9 else [1, 0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        rt = radius if top_radius is None else top_radius
        ang = np.linspace(0, 2 * np.pi, sides + 1)
        ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
        b = base + radius * ring
        t = base + a * length + rt * ring
        for i in range(sides):
            n = ring[i] + ring[i + 1]
            n /= max(np.linalg.norm(n), 1e-12)
            self.triangles(
                np.stack([b[i], b[i + 1], t[i + 1], b[i], t[i + 1], t[i]]),
                np.tile(n, (6, 1)),
                colour,
            )
        top_c = base + a * length
        if rt > 0:
            for i in range(sides):
                self.triangles(np.stack([top_c, t[i], t[i + 1]]), np.tile(a, (3, 1)), colour)
        for i in range(sides):
            self.triangles(np.stack([base, b[i + 1], b[i]]), np.tile(-a, (3, 1)), colour)

    def sphere(self, centre, radius, colour: Colour, rings: int = 6, sides: int = 10) -> None:
        c = np.asarray(centre, np.float64)
        th = np.linspace(0, np.pi, rings + 1)
        ph = np.linspace(0, 2 * np.pi, sides + 1)
        pts = np.stack(
            [
                np.sin(th)[:, None] * np.cos(ph),
                np.sin(th)[:, None] * np.sin(ph),
                np.cos(th)[:, None] * np.ones_like(ph),
            ],
            -1,
        )
        for i in range(rings):
            for j in range(sides):
                q = [pts[i, j], pts[i + 1, j], pts[i + 1, j + 1], pts[i, j + 1]]
                p = np.stack([q[0], q[1], q[2], q[0], q[2], q[3]])
                self.triangles(c + radius * p, p, colour)

    def ribbon(self, left: np.ndarray, right: np.ndarray, z: float, colour: Colour) -> None:
        """A flat strip between two (N, 2) polylines at height ``z`` (left of travel first)."""
        L = np.c_[left, np.full(len(left), z)]
        R = np.c_[right, np.full(len(right), z)]
        p = np.stack([R[:-1], R[1:], L[1:], R[:-1], L[1:], L[:-1]], 1).reshape(-1, 3)
        self.triangles(p, np.tile([0, 0, 1], (len(p), 1)), colour)

    def wall(self, line: np.ndarray, z0: float, z1: float, colour: Colour) -> None:
        """A vertical strip along an (N, 2) polyline (facing its right side)."""
        B = np.c_[line, np.full(len(line), z0)]
        T = np.c_[line, np.full(len(line), z1)]
        d = np.diff(line, axis=0)
        n = np.c_[d[:, 1], -d[:, 0], np.zeros(len(d))]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        p = np.stack([B[:-1], B[1:], T[1:], B[:-1], T[1:], T[:-1]], 1).reshape(-1, 3)
        self.triangles(p, np.repeat(n, 6, axis=0), colour)

    def node(self, name: str):
        """One Panda3D GeomNode of all the triangles."""
        from panda3d.core import Geom, GeomNode, GeomTriangles, GeomVertexData

        pos = np.concatenate(self.pos)
        data = np.concatenate(
            [pos, np.concatenate(self.nrm), np.concatenate(self.col), np.concatenate(self.uv)], 1
        ).astype(np.float32)
        fmt = _vertex_format()
        vdata = GeomVertexData(name, fmt, Geom.UHStatic)
        vdata.uncleanSetNumRows(len(pos))
        dst = np.frombuffer(memoryview(vdata.modifyArray(0)).cast("B"), dtype=np.float32)
        dst[:] = data.ravel()
        prim = GeomTriangles(Geom.UHStatic)
        prim.setIndexType(Geom.NTUint32)
        idx = prim.modifyVertices()
        idx.uncleanSetNumRows(len(pos))
        ids = np.frombuffer(memoryview(idx).cast("B"), dtype=np.uint32)
        ids[:] = np.arange(len(pos), dtype=np.uint32)
        geom = Geom(vdata)
        geom.addPrimitive(prim)
        gn = GeomNode(name)
        gn.addGeom(geom)
        return gn


_FORMAT = None


def _vertex_format():
    """Position, normal, colour (4 float32, so numpy fills rows directly) and uv."""
    global _FORMAT
    if _FORMAT is None:
        from panda3d.core import Geom, GeomVertexArrayFormat, GeomVertexFormat, InternalName

        a = GeomVertexArrayFormat()
        a.addColumn(InternalName.getVertex(), 3, Geom.NTFloat32, Geom.CPoint)
        a.addColumn(InternalName.getNormal(), 3, Geom.NTFloat32, Geom.CNormal)
        a.addColumn(InternalName.getColor(), 4, Geom.NTFloat32, Geom.CColor)
        a.addColumn(InternalName.getTexcoord(), 2, Geom.NTFloat32, Geom.CTexcoord)
        _FORMAT = GeomVertexFormat.registerFormat(GeomVertexFormat(a))
    return _FORMAT
