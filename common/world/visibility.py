"""Where each box falls in each camera, and how much of each agent the cameras actually see.

- :func:`box_corners` gives a box's eight corners (global frame) from its centre, size and yaw.
- :func:`project_box` clips a box against the camera's near plane and projects it: the convex
  hull of what is in front of the camera, its area inside the image and its bounding rectangle.
- :func:`pixel_counts` counts each agent's pixels in the instance masks (what is not occluded).

The visible fraction of an agent is ``visible pixels / (hull pixels x fill)`` summed over the six
cameras, where ``fill`` is the share of its projected hull that the class's shape covers when
nothing is in front of it (measured by :meth:`common.world.render.Renderer.fill_factors`, since
a cone or a pedestrian covers less of its box than a bus). It is binned into nuScenes' four
visibility levels. ``num_lidar_pts`` of an annotation is its visible pixel count over the six
cameras at the rendered size (this world has no LiDAR; a count of 0 means no camera sees it, and
the devkit's evaluation then drops the box as it drops boxes without points).
"""

from __future__ import annotations

import numpy as np

from common.perception.detections import BOX_CORNER_SIGNS, BOX_EDGES
from common.world.rig import CAMERAS, intrinsic_for, pose_matrix, sensor_matrix, yaw_quaternion

NEAR = 0.3


def box_corners(centre, size, yaw: float) -> np.ndarray:
    """(8, 3) corners of a box (centre, (w, l, h), heading of its length): bottom four, then top."""
    w, ln, h = size
    sx, sy, sz = BOX_CORNER_SIGNS
    x = sx * ln / 2
    y = sy * w / 2
    z = sz * h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * x - s * y, s * x + c * y, z], 1) + np.asarray(centre, np.float64)


def global_to_camera(ego_xy, ego_yaw: float, camera_index: int) -> np.ndarray:
    """4x4 global -> camera transform for the ego at ``ego_xy`` heading ``ego_yaw``."""
    ego = pose_matrix((float(ego_xy[0]), float(ego_xy[1]), 0.0), yaw_quaternion(float(ego_yaw)))
    return np.linalg.inv(ego @ sensor_matrix(CAMERAS[camera_index]))


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of (N, 2) points, Andrew's monotone chain."""
    pts = sorted(set(map(tuple, np.round(points, 6))))
    if len(pts) < 3:
        return np.array(pts, dtype=np.float64).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def _clip(poly: np.ndarray, w: float, h: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon to the image rectangle [0, w] x [0, h]."""
    out = [tuple(p) for p in poly]
    for axis, bound, keep_less in ((0, 0.0, False), (0, w, True), (1, 0.0, False), (1, h, True)):
        src, out = out, []
        if not src:
            break
        for i, cur in enumerate(src):
            prev = src[i - 1]
            cin = cur[axis] <= bound if keep_less else cur[axis] >= bound
            pin = prev[axis] <= bound if keep_less else prev[axis] >= bound
            if cin != pin:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append(tuple(prev[k] + t * (cur[k] - prev[k]) for k in range(2)))
            if cin:
                out.append(cur)
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def project_box(corners: np.ndarray, g2c: np.ndarray, k: np.ndarray, size_hw):
    """The box's projected hull clipped to the image: (area in pixels, (u0, v0, u1, v1) or None,
    whether the whole box is in front of the camera and inside the image)."""
    h, w = size_hw
    cam = (g2c[:3, :3] @ corners.T).T + g2c[:3, 3]
    front = cam[:, 2] >= NEAR
    if not front.any():
        return 0.0, None, False
    pts = [cam[front]]
    for a, b in BOX_EDGES:  # where an edge crosses the near plane
        za, zb = cam[a, 2], cam[b, 2]
        if (za >= NEAR) != (zb >= NEAR):
            t = (NEAR - za) / (zb - za)
            pts.append((cam[a] + t * (cam[b] - cam[a]))[None])
    p = np.concatenate(pts)
    uv = (k @ p.T).T
    uv = uv[:, :2] / uv[:, 2:3]
    hull = _hull(uv)
    inside = bool(front.all() and np.all((uv >= 0) & (uv <= [w, h])))
    clipped = _clip(hull, float(w), float(h))
    if len(clipped) < 3:
        return 0.0, None, inside
    rect = (*clipped.min(0).tolist(), *clipped.max(0).tolist())
    return _area(clipped), tuple(rect), inside


def pixel_counts(masks: np.ndarray, num_agents: int) -> np.ndarray:
    """(6, num_agents) visible pixels of each agent in each camera's mask (ids are index + 1)."""
    out = np.zeros((masks.shape[0], num_agents), np.int64)
    for i, m in enumerate(masks):
        counts = np.bincount(m.ravel(), minlength=num_agents + 1)
        out[i] = counts[1 : num_agents + 1]
    return out


def mask_rect(mask: np.ndarray, agent_index: int):
    """Bounding rectangle (u0, v0, u1, v1) of an agent's pixels in one mask, or None."""
    ys, xs = np.nonzero(mask == agent_index + 1)
    if len(xs) == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def rect_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def hull_areas(scene, k: int, size_hw) -> np.ndarray:
    """(6, num_agents) projected hull area in pixels of every agent at key frame ``k``."""
    out = np.zeros((len(CAMERAS), len(scene.agents)))
    for c in range(len(CAMERAS)):
        g2c = global_to_camera(scene.ego_xy[k], scene.ego_yaw[k], c)
        kk = intrinsic_for(CAMERAS[c], size_hw)
        for a in scene.agents:
            corners = box_corners(a.centre(k), a.size, float(a.yaw[k]))
            out[c, a.index] = project_box(corners, g2c, kk, size_hw)[0]
    return out
