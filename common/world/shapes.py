"""What each class looks like: a mesh that fills its annotated box (w, l, h), in the agent's frame
(x along its length, y left, z up, origin on the ground under the box centre).

The shapes are simple but distinct per class, so a camera can tell them apart: a car has a body,
a glass cabin and four wheels; a truck a cab and a taller cargo box; a bus a long body with a
window band; a trailer a container on wheels and a hitch; a construction vehicle a cab, a boom and
tracks; cycles two wheels, a frame and (ridden) a rider; a pedestrian legs in mid-stride, a
torso, swinging arms and a head; a cone an orange cone with a white band; a barrier a striped or
concrete block.
Each box is its shape's tight box, and the thin classes' shapes reach its four vertical edges
(where the box's sides in any view come from), so the box fits what the camera sees
(tests/test_world_shapes.py).
"""

from __future__ import annotations

import numpy as np

from common.world.meshes import Mesh, rgb

BLACK = (0.05, 0.05, 0.05)
GLASS = (0.12, 0.16, 0.22)
GREY = (0.45, 0.45, 0.47)
SKIN = (0.85, 0.66, 0.5)
WHITE = (0.93, 0.93, 0.93)


def _wheels(m: Mesh, ln: float, w: float, r: float, xs, width: float = 0.25) -> None:
    for x in xs:
        for side in (-1, 1):
            y0 = side * (w / 2 - width) if side > 0 else -w / 2
            m.cylinder(
                (x, y0 if side < 0 else w / 2 - width, r), (0, 1, 0), r, width, BLACK, sides=12
            )


def car(w, ln, h, colour) -> Mesh:
    m = Mesh()
    c = rgb(colour)
    r = min(0.34, 0.2 * h)
    body_h = 0.55 * h
    m.box((0, 0, r * 0.6 + (body_h - r * 0.6) / 2), (ln, w - 0.02, body_h - r * 0.6), c)
    m.box((-0.05 * ln, 0, body_h + (h - body_h) / 2), (0.52 * ln, 0.86 * w, h - body_h), GLASS)
    m.box((-0.05 * ln, 0, h - 0.03), (0.5 * ln, 0.84 * w, 0.06), c)  # roof
    _wheels(m, ln, w, r, (0.32 * ln, -0.32 * ln))
    for side in (-1, 1):  # lights
        m.box(
            (ln / 2 - 0.02, side * 0.33 * w, 0.42 * h), (0.04, 0.18 * w, 0.08 * h), (1.0, 0.95, 0.8)
        )
        m.box(
            (-ln / 2 + 0.02, side * 0.33 * w, 0.42 * h),
            (0.04, 0.18 * w, 0.08 * h),
            (0.7, 0.05, 0.05),
        )
    return m


def truck(w, ln, h, colour) -> Mesh:
    m = Mesh()
    r = 0.45
    cab_l = min(2.2, 0.3 * ln)
    m.box((ln / 2 - cab_l / 2, 0, r + (0.75 * h - r) / 2), (cab_l, w, 0.75 * h - r), rgb(colour))
    m.box((ln / 2 - 0.02, 0, 0.6 * h), (0.04, 0.8 * w, 0.2 * h), GLASS)
    cargo = (0.92, 0.92, 0.9) if colour[0] < 200 else (0.55, 0.58, 0.62)
    m.box(
        (-cab_l / 2 - 0.1, 0, r + 0.2 + (h - r - 0.2) / 2),
        (ln - cab_l - 0.2, w, h - r - 0.2),
        cargo,
    )
    _wheels(m, ln, w, r, (ln / 2 - 0.6 * cab_l, -0.15 * ln, -0.38 * ln), width=0.35)
    return m


def bus(w, ln, h, colour) -> Mesh:
    m = Mesh()
    c = rgb(colour)
    r = 0.5
    m.box((0, 0, 0.3 + (h - 0.3) / 2), (ln, w - 0.04, h - 0.3), c)
    m.box((0, 0, 0.63 * h), (ln * 0.96, w, 0.28 * h), GLASS)  # window band
    m.box((ln / 2 - 0.01, 0, 0.55 * h), (0.02, 0.9 * w, 0.5 * h), GLASS)  # windscreen
    m.box((0, 0, h - 0.05), (ln * 0.9, w * 0.7, 0.1), WHITE)
    _wheels(m, ln, w, r, (0.32 * ln, -0.3 * ln), width=0.35)
    return m


def trailer(w, ln, h, colour) -> Mesh:
    m = Mesh()
    r = 0.45
    m.box((0.06 * ln, 0, 1.2 + (h - 1.2) / 2), (0.88 * ln, w - 0.02, h - 1.2), rgb(colour))
    for k in np.linspace(-0.4, 0.48, 8):  # container ribs
        m.box(
            (k * ln, 0, 1.2 + (h - 1.2) / 2),
            (0.08, w, h - 1.22),
            tuple(0.8 * v for v in rgb(colour)),
        )
    m.box((0.06 * ln, 0, 1.05), (0.88 * ln, 0.5 * w, 0.3), GREY)  # chassis
    m.box((-0.44 * ln, 0, 0.9), (0.12 * ln, 0.2, 0.12), GREY)  # hitch to the box's back face
    _wheels(m, ln, w, r, (0.3 * ln, 0.38 * ln), width=0.35)
    m.box((-0.36 * ln, 0, 0.5), (0.06, 0.2, 1.0), GREY)  # landing legs
    return m


def construction(w, ln, h, colour) -> Mesh:
    m = Mesh()
    c = rgb(colour)
    m.box((-0.1 * ln, 0, 0.45), (0.8 * ln, w, 0.9), BLACK)  # tracks
    m.box((-0.125 * ln, 0, 0.9 + 0.35), (0.75 * ln, 0.9 * w, 0.7), c)  # body
    m.box((-0.15 * ln, 0.15 * w, 1.6 + (h - 1.6) / 2), (0.3 * ln, 0.45 * w, h - 1.6), GLASS)
    m.box((-0.15 * ln, 0.15 * w, h - 0.05), (0.32 * ln, 0.47 * w, 0.1), c)
    # boom to the front face of the box, and its bucket
    m.box((0.25 * ln, -0.2 * w, 0.55 * h), (0.5 * ln, 0.25 * w, 0.22), c)
    m.box((0.47 * ln, -0.2 * w, 0.3 * h), (0.06 * ln, 0.35 * w, 0.6 * h), GREY)
    return m


def _limb(m: Mesh, a, b, radius: float, colour, sides: int = 6) -> None:
    """A round limb (a cylinder) from point ``a`` to point ``b``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = b - a
    m.cylinder(a, d, radius, float(np.linalg.norm(d)), colour, sides=sides)


def _rider(m: Mesh, x: float, seat: float, bar, pedal, w: float, h: float, colour) -> None:
    """A rider sitting at ``x``, leaning forward: hands on the handlebar at ``bar`` = (x, z), feet
    on the pedals at ``pedal`` = (x, z), and the top of the helmet at the box's top."""
    c = rgb(colour)
    helmet, head = 0.1, 0.11
    shoulder = (x + 0.45 * (bar[0] - x), h - helmet - 2 * head + 0.03)
    _limb(m, (x, 0, seat), (shoulder[0], 0, shoulder[1]), 0.22 * w, c, sides=8)  # the torso
    hx = shoulder[0] + 0.04
    m.sphere((hx, 0, shoulder[1] + head - 0.01), head, SKIN)
    m.box((hx - 0.02, 0, h - helmet / 2), (0.3, 0.36 * w, helmet), WHITE)
    for side in (-1, 1):
        arm = (shoulder[0], side * 0.2 * w, shoulder[1] - 0.05)
        _limb(m, arm, (bar[0], side * 0.38 * w, bar[1]), 0.04, c)
        leg = (x, side * 0.14 * w, seat + 0.05)
        _limb(m, leg, (pedal[0], side * 0.32 * w, pedal[1]), 0.05, (0.15, 0.15, 0.25))


def cycle(w, ln, h, colour, *, motor: bool, rider: bool, rider_colour=(40, 40, 120)) -> Mesh:
    """Two wheels reaching the box's front and back, a handlebar across its front, a carrier (a
    bicycle's panniers, a motorcycle's tail) across its back, pedals or foot pegs across its
    middle, and a rider whose helmet is the box's top. Without a rider, a motorcycle's windscreen
    is its top, and a bicycle's raised handlebar and saddle."""
    m = Mesh()
    c = rgb(colour)
    r = (0.32 if motor else 0.34) * min(1.0, ln / 2)
    tyre = min(0.12 if motor else 0.06, w / 3)
    for x in (ln / 2 - r, -ln / 2 + r):
        m.cylinder((x, -tyre / 2, r), (0, 1, 0), r, tyre, BLACK, sides=12)
    seat = 0.75 * r * 2 if motor else 0.85 * r * 2
    m.box((0, 0, r + (seat - r) / 2), (ln - 2 * r, 0.1 if not motor else 0.35, seat - r), c)
    bar = h - 0.03 if not (rider or motor) else seat + 0.1
    m.box((ln / 2 - r / 2, 0, (r + bar) / 2), (0.06, 0.06, bar - r), GREY)  # fork and stem
    m.box((ln / 2 - 0.06, 0, bar), (0.12, w, 0.06), GREY)  # handlebar across the box
    if not rider and motor:  # a touring motorcycle's windscreen is its top
        m.box((ln / 2 - 0.22, 0, (bar + h) / 2 - 0.05), (0.04, 0.55 * w, h - bar + 0.1), GLASS)
    elif not rider:  # a tall bicycle: its saddle and handlebar are the top
        m.box((-0.2 * ln, 0, (seat + h) / 2), (0.05, 0.05, h - seat), c)  # seat tube
        m.box(
            ((ln / 2 - r / 2 - 0.2 * ln) / 2, 0, h - 0.15),
            (ln / 2 - r / 2 + 0.2 * ln, 0.05, 0.05),
            c,
        )
        m.box((-0.2 * ln, 0, h - 0.025), (0.26, 0.14, 0.05), BLACK)
    m.box(
        (-ln / 2 + 0.18, 0, 0.55 * seat + 0.1),
        (0.36, w, 0.2 if motor else 0.14),
        GREY if not motor else c,
    )
    pedal = (0.05 * ln, 0.35 * r)
    m.box((pedal[0], 0, pedal[1]), (0.14, w, 0.06), BLACK)
    if rider:
        _rider(m, -0.1 * ln, seat, (ln / 2 - 0.08, bar), pedal, w, h, rider_colour)
    return m


def pedestrian(w, ln, h, colour, mirror: bool = False) -> Mesh:
    """A pedestrian in mid-stride, as a crossing sign draws one: the right foot forward and the
    left arm swinging forward, so the shoes and the hands are the box's four corners; the head is
    its top. ``mirror`` swaps left and right."""
    m = Mesh()
    c = rgb(colour)
    trousers = (0.15, 0.15, 0.25)
    s = -1.0 if mirror else 1.0
    hip, shoulder = 0.5 * h, 0.8 * h
    head = 0.065 * h
    shoe = (0.34 * ln, 0.16 * w, 0.05 * h)
    hand = (0.12 * ln, 0.12 * w, 0.07 * h)
    for fwd in (1, -1):  # the right foot (y < 0) forward, the left back
        y = -fwd * s * (w / 2 - shoe[1] / 2)
        xs = fwd * (ln / 2 - shoe[0] / 2)
        m.box((xs, y, shoe[2] / 2), shoe, BLACK)
        _limb(
            m,
            (xs - fwd * 0.2 * shoe[0], y, 0.6 * shoe[2]),
            (0, y * 0.35, hip + 0.03),
            0.07 * w,
            trousers,
        )
        # the arm on the other side swings the same way as this leg
        yh = fwd * s * (w / 2 - hand[1] / 2)
        xh = fwd * (ln / 2 - hand[0] / 2)
        zh = 0.47 * h
        m.box((xh, yh, zh), hand, SKIN)
        _limb(m, (0, yh * 0.75, shoulder - 0.03 * h), (xh, yh, zh + hand[2] / 2), 0.055 * w, c)
    m.box((0, 0, (hip + shoulder) / 2), (0.3 * ln, 0.6 * w, shoulder - hip), c)
    m.box((0, 0, hip + 0.02 * h), (0.3 * ln, 0.5 * w, 0.08 * h), trousers)
    m.cylinder((0, 0, shoulder), (0, 0, 1), 0.05 * h * 0.6, 0.05 * h, SKIN, sides=6)
    m.sphere((0, 0, h - head), head, SKIN)
    m.box(
        (-0.25 * head, 0, h - 0.6 * head), (1.6 * head, 1.7 * head, 1.2 * head), (0.2, 0.13, 0.07)
    )
    return m


def cone(w, ln, h, colour) -> Mesh:
    m = Mesh()
    m.box((0, 0, 0.02), (ln, w, 0.04), BLACK)
    m.cylinder(
        (0, 0, 0.04), (0, 0, 1), 0.42 * min(w, ln), h - 0.04, rgb(colour), sides=12, top_radius=0.03
    )
    m.cylinder(
        (0, 0, 0.45 * h),
        (0, 0, 1),
        0.25 * min(w, ln) + 0.005,
        0.15 * h,
        WHITE,
        sides=12,
        top_radius=0.19 * min(w, ln) + 0.005,
    )
    return m


def barrier(w, ln, h, colour) -> Mesh:
    # a barrier's long side is its width (nuScenes' barrier boxes: w about 2.5 m, l about 0.5 m)
    m = Mesh()
    c = rgb(colour)
    if colour[0] > 215 and colour[1] < 100:  # red and white stripes
        n = 5
        for i in range(n):
            y = -w / 2 + (i + 0.5) * w / n
            m.box((0, y, 0.675 * h), (0.35 * ln, w / n, 0.65 * h), c if i % 2 == 0 else WHITE)
        for y in (-0.42 * w, 0.42 * w):
            m.box((0, y, 0.35 * h / 2), (ln, 0.1, 0.35 * h), GREY)
    else:  # a concrete jersey barrier
        m.box((0, 0, 0.2 * h), (ln, w, 0.4 * h), c)
        m.box((0, 0, 0.4 * h + 0.3 * h), (0.5 * ln, w, 0.6 * h), c)
    return m


def agent_mesh(name: str, size, colour, *, rider: bool = True, seed: int = 0) -> Mesh:
    """The mesh of an agent of class ``name`` whose box is ``size`` = (w, l, h)."""
    w, ln, h = size
    if name == "car":
        return car(w, ln, h, colour)
    if name == "truck":
        return truck(w, ln, h, colour)
    if name == "bus":
        return bus(w, ln, h, colour)
    if name == "trailer":
        return trailer(w, ln, h, colour)
    if name == "construction_vehicle":
        return construction(w, ln, h, colour)
    if name in ("motorcycle", "bicycle"):
        palette = ((40, 40, 120), (120, 30, 30), (30, 100, 60), (200, 150, 100))
        return cycle(
            w,
            ln,
            h,
            colour,
            motor=name == "motorcycle",
            rider=rider,
            rider_colour=palette[seed % len(palette)],
        )
    if name == "pedestrian":
        return pedestrian(w, ln, h, colour, mirror=seed % 2 == 1)
    if name == "traffic_cone":
        return cone(w, ln, h, colour)
    if name == "barrier":
        return barrier(w, ln, h, colour)
    raise ValueError(f"no shape for class {name!r}")
