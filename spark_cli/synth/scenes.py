"""The three synthetic scene types of the paper's experiments (Section IV.1), built from primitives.

World frame: metres, z up, origin on the floor at the room centre. The room is ROOM = 5 x 4.4 x 2.8 m.
    structured  room (walls, floor, ceiling), two tables, chairs, a cabinet, a corridor behind a doorway (+x)
    complex     the room (no corridor) filled with clutter: stacks, spheres, thin rods, a shelf, a fence, a tree
    dynamic     structured + a walking person (articulated primitives), a swinging arm on a table, a sliding box

`build_scene(kind, seed, t)` -> (static_mesh, dynamic_mesh). The static mesh does not depend on t; the dynamic one
is empty except for `dynamic`. The seed jitters the layout (positions, sizes, rotations) and the colors.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation

from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.synth.mesh import Mesh, box, concat, cylinder, ellipsoid, empty, sphere

SCENES = ("structured", "complex", "dynamic")
ROOM = (5.0, 4.4, 2.8)  # x, y, z extent in metres
CENTER = np.array([0.0, 0.0, 0.75])  # what the cameras look at (table height)
WALL = 0.1  # wall thickness, m

# Object-id ranges: the texture picks a base color and pattern seed per id.
_DYNAMIC_ID = 1000


def _rz(deg: float) -> np.ndarray:
    return se3.make(Rotation.from_euler("z", deg, degrees=True).as_matrix(), np.zeros(3))


def _at(x: float, y: float, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = _rz(yaw_deg)
    T[:3, 3] = (x, y, z)
    return T


class _Ids:
    """Hands out consecutive object ids so every primitive group gets its own color."""

    def __init__(self, start: int = 0):
        self.n = start

    def __call__(self) -> int:
        self.n += 1
        return self.n


def _room(ids: _Ids, corridor: bool) -> list[Mesh]:
    X, Y, Z = ROOM[0] / 2, ROOM[1] / 2, ROOM[2]
    w = WALL
    parts = [
        box((-X - w, -Y - w, -w), (X + w, Y + w, 0.0), ids()),  # floor
        box((-X - w, -Y - w, Z), (X + w, Y + w, Z + w), ids()),  # ceiling
        box((-X - w, -Y - w, 0), (X + w, -Y, Z), ids()),  # wall y-
        box((-X - w, Y, 0), (X + w, Y + w, Z), ids()),  # wall y+
        box((-X - w, -Y, 0), (-X, Y, Z), ids()),  # wall x-
    ]
    if not corridor:
        parts.append(box((X, -Y, 0), (X + w, Y, Z), ids()))  # wall x+
        return parts
    # Wall x+ with a doorway (|y| < 0.6, z < 2.2) leading into a 3 m corridor.
    d, hgt, L = 0.6, 2.2, 3.0
    wid = ids()
    parts += [
        box((X, -Y, 0), (X + w, -d, Z), wid),
        box((X, d, 0), (X + w, Y, Z), wid),
        box((X, -d, hgt), (X + w, d, Z), wid),
        box((X, -d - w, -w), (X + L, d + w, 0), ids()),  # corridor floor
        box((X, -d - w, hgt), (X + L, d + w, hgt + w), ids()),  # corridor ceiling
        box((X + w, -d - w, 0), (X + L, -d, hgt), ids()),  # corridor side walls
        box((X + w, d, 0), (X + L, d + w, hgt), ids()),
        box((X + L, -d - w, 0), (X + L + w, d + w, hgt), ids()),  # corridor end
    ]
    return parts


def _table(ids: _Ids, T: np.ndarray, size=(1.2, 0.8), height: float = 0.75) -> list[Mesh]:
    sx, sy = size[0] / 2, size[1] / 2
    top, leg = 0.04, 0.05
    lid = ids()
    parts = [box((-sx, -sy, height - top), (sx, sy, height), ids(), T)]
    for cx in (-sx + leg, sx - 2 * leg):
        for cy in (-sy + leg, sy - 2 * leg):
            parts.append(box((cx, cy, 0), (cx + leg, cy + leg, height - top), lid, T))
    return parts


def _chair(ids: _Ids, T: np.ndarray) -> list[Mesh]:
    s, h, leg = 0.22, 0.45, 0.04
    lid = ids()
    parts = [box((-s, -s, h - 0.04), (s, s, h), ids(), T), box((-s, s - 0.04, h), (s, s, h + 0.45), ids(), T)]
    for cx in (-s, s - leg):
        for cy in (-s, s - leg):
            parts.append(box((cx, cy, 0), (cx + leg, cy + leg, h - 0.04), lid, T))
    return parts


def _tabletop_things(ids: _Ids, rng: np.random.Generator, T: np.ndarray, height: float, half=(0.5, 0.3)) -> list[Mesh]:
    parts = []
    for _ in range(4):
        x, y = rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1])
        kind = rng.integers(3)
        p = T[:3, :3] @ np.array([x, y, 0]) + T[:3, 3] + [0, 0, height]
        if kind == 0:
            s = rng.uniform(0.08, 0.2, size=3)
            parts.append(box(-s / 2 * [1, 1, 0], s / 2 * [1, 1, 2], ids(), _at(*p, yaw_deg=rng.uniform(0, 90))))
        elif kind == 1:
            r = rng.uniform(0.03, 0.06)
            parts.append(cylinder(p, p + [0, 0, rng.uniform(0.08, 0.2)], r, ids()))
        else:
            r = rng.uniform(0.05, 0.1)
            parts.append(sphere(p + [0, 0, r], r, ids()))
    return parts


def _box_stack(ids: _Ids, rng: np.random.Generator, x: float, y: float) -> list[Mesh]:
    """1-3 boxes (15-50 cm) stacked at (x, y), each turned and shifted a little."""
    parts, z = [], 0.0
    for _ in range(rng.integers(1, 4)):
        s = rng.uniform(0.15, 0.5, size=3)
        parts.append(box(-s / 2 * [1, 1, 0], s / 2 * [1, 1, 2], ids(), _at(x, y, z, rng.uniform(0, 90))))
        z += s[2]
        x, y = x + rng.uniform(-0.05, 0.05), y + rng.uniform(-0.05, 0.05)
    return parts


def _shelf(obj: int, T: np.ndarray) -> list[Mesh]:
    """An open shelf 1 x 0.3 x 1.42 m (five 2 cm boards between two sides), long axis along local x."""
    parts = [box((-0.5, -0.15, 0.35 * k), (0.5, 0.15, 0.35 * k + 0.02), obj, T) for k in range(5)]
    return parts + [box((sx, -0.15, 0), (sx + 0.02, 0.15, 1.42), obj, T) for sx in (-0.5, 0.48)]


@functools.lru_cache(maxsize=8)
def _structured_static(seed: int) -> Mesh:
    rng = np.random.default_rng([seed, 1])
    ids = _Ids()
    parts = _room(ids, corridor=True)
    # Central table with chairs on its long sides, a second small table, a cabinet and a shelf on the walls.
    j = rng.uniform(-0.15, 0.15, size=4)
    Tt = _at(0.2 + j[0], 0.1 + j[1], yaw_deg=10 * j[2])
    parts += _table(ids, Tt)
    parts += _tabletop_things(ids, rng, Tt, 0.75)
    for sx in (-1, 1):
        for k, yy in enumerate((-0.25, 0.3)):
            yaw = (90 if sx < 0 else -90) + rng.uniform(-20, 20)
            p = Tt[:3, :3] @ np.array([sx * (0.85 + rng.uniform(0, 0.15)), yy, 0]) + Tt[:3, 3]
            parts += _chair(ids, _at(p[0], p[1], yaw_deg=yaw))
    T2 = _at(-1.9 + 0.3 * j[3], 1.6, yaw_deg=rng.uniform(-10, 10))  # in a corner, outside the camera ring
    parts += _table(ids, T2, size=(0.8, 0.6), height=0.7)
    parts += _tabletop_things(ids, rng, T2, 0.7, half=(0.3, 0.2))
    X, Y = ROOM[0] / 2, ROOM[1] / 2
    parts.append(box((-X, -Y, 0), (-X + 0.5, -Y + 1.4, 1.1), ids()))  # cabinet
    for k in range(4):  # wall shelf boards with a few boxes
        z = 0.6 + 0.45 * k
        parts.append(box((0.6, Y - 0.3, z), (2.0, Y, z + 0.03), ids()))
        s = rng.uniform(0.1, 0.25)
        x0 = rng.uniform(0.65, 2.0 - s)
        parts.append(box((x0, Y - 0.28, z + 0.03), (x0 + s, Y - 0.05, z + 0.03 + rng.uniform(0.1, 0.35)), ids()))
    parts.append(box((-2.0, -Y + 0.0, 0.9), (-0.8, -Y + 0.05, 1.9), ids()))  # a picture on the wall
    return concat(parts)


@functools.lru_cache(maxsize=8)
def _complex_static(seed: int) -> Mesh:
    rng = np.random.default_rng([seed, 2])
    ids = _Ids()
    parts = _room(ids, corridor=False)
    # Stacks of boxes.
    for _ in range(6):
        parts += _box_stack(ids, rng, rng.uniform(-1.2, 1.2), rng.uniform(-0.9, 0.9))
    # Spheres and cylinders of many sizes.
    for _ in range(10):
        x, y = rng.uniform(-1.3, 1.3), rng.uniform(-1.0, 1.0)
        r = rng.uniform(0.06, 0.3)
        parts.append(sphere((x, y, r + rng.choice([0.0, 0.4])), r, ids()))
    for _ in range(8):
        x, y = rng.uniform(-1.3, 1.3), rng.uniform(-1.0, 1.0)
        parts.append(cylinder((x, y, 0), (x, y, rng.uniform(0.2, 1.2)), rng.uniform(0.04, 0.2), ids()))
    # Thin parts: rods leaning at angles, a fence of thin bars, a shelf with thin boards.
    for _ in range(10):
        p = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.9, 0.9), 0.0])
        d = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.6, 1.5)])
        parts.append(cylinder(p, p + d, rng.uniform(0.008, 0.02), ids(), segments=10))
    fid = ids()
    y0 = rng.uniform(-1.0, 1.0)
    for k in range(14):
        x = -1.0 + 0.12 * k
        parts.append(box((x, y0, 0), (x + 0.02, y0 + 0.02, 1.0), fid))
    parts.append(box((-1.0, y0, 0.95), (0.6, y0 + 0.02, 1.0), fid))
    sh = _at(-2.3, rng.uniform(-1.0, 1.0), yaw_deg=90 + rng.uniform(-8, 8))  # against the x- wall
    parts += _shelf(ids(), sh)
    # A tree: trunk and recursive thin branches.
    base = np.array([rng.uniform(0.2, 0.6), rng.uniform(-0.5, 0.5), 0.0])
    stack = [(base, np.array([0, 0, 1.0]), 0.7, 0.05, 0)]
    tid = ids()
    while stack:
        p, d, L, r, depth = stack.pop()
        q = p + d * L
        parts.append(cylinder(p, q, r, tid, segments=10))
        if depth < 3:
            for _ in range(3):
                nd = d + rng.normal(scale=0.6, size=3)
                nd[2] = abs(nd[2]) + 0.2
                stack.append((q, nd / np.linalg.norm(nd), L * 0.65, r * 0.6, depth + 1))
        else:
            parts.append(ellipsoid(q, (0.08, 0.05, 0.02), ids(), n_lat=6, n_lon=10, R=Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()))
    return concat(parts)


def _limb(length: float, radius: float, obj: int, T: np.ndarray, tex_offset) -> Mesh:
    """A limb hanging down from its joint (local -z), moved by T; texture stays in the limb's rest frame."""
    local = cylinder((0, 0, 0), (0, 0, -length), radius, obj, segments=14)
    m = local.transformed(T)
    return Mesh(m.vertices, m.triangles, local.vertices + tex_offset, m.obj)


def _ry(rad: float) -> np.ndarray:
    return se3.make(Rotation.from_euler("y", rad).as_matrix(), np.zeros(3))


def _tr(x, y, z) -> np.ndarray:
    return se3.make(np.eye(3), (x, y, z))


def _person(t: float, seed: int) -> Mesh:
    """The dynamic scene's walker: back and forth along x at y0, inside the camera ring."""
    rng = np.random.default_rng([seed, 3])
    y0 = -0.8 + rng.uniform(-0.03, 0.03)
    return walker(t, (-1.1, y0), (1.1, y0), 0.6, rng.uniform(0, 1))


def walker(t: float, a, b, speed: float, phase0: float, first_id: int = _DYNAMIC_ID) -> Mesh:
    """A walking person: torso, head, arms and legs as primitives driven by a gait cycle (non-rigid as a whole),
    walking back and forth between floor points a and b (x, y) at `speed` m/s; phase0 in [0, 1) offsets the
    walk; object ids start after first_id (a second walker needs its own range)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    x_span = np.linalg.norm(b - a) / 2
    period = 4 * x_span / speed
    s = (t * speed / (2 * x_span) + phase0) % 2.0  # 0..2: forward then back
    x, y0 = a + (s if s < 1 else 2 - s) * (b - a)
    heading = float(np.degrees(np.arctan2(*(b - a)[::-1]))) + (0.0 if s < 1 else 180.0)
    phase = 2 * np.pi * 0.9 * t + 2 * np.pi * t / period
    bob = 0.025 * abs(np.cos(phase))
    body = _at(x, y0, bob, heading)
    ids = _Ids(first_id)
    parts = []

    def rigid(local: Mesh, T: np.ndarray, off) -> Mesh:
        m = local.transformed(T)
        return Mesh(m.vertices, m.triangles, local.vertices + off, m.obj)

    parts.append(rigid(ellipsoid((0, 0, 0), (0.13, 0.2, 0.3), ids()), body @ _tr(0, 0, 1.18) @ _ry(0.05 * np.sin(2 * phase)), (10, 0, 0)))
    parts.append(rigid(sphere((0, 0, 0), 0.11, ids()), body @ _tr(0.01, 0, 1.62), (11, 0, 0)))
    parts.append(rigid(cylinder((0, 0, 0), (0, 0, 0.1), 0.05, ids()), body @ _tr(0, 0, 1.45), (12, 0, 0)))
    leg_id, arm_id = ids(), ids()
    for side, sgn in ((1, 1.0), (-1, -1.0)):
        a = sgn * 0.45 * np.sin(phase)
        knee = 0.6 * max(0.0, np.sin(phase + sgn * np.pi / 2 + np.pi / 2)) * 0.8
        hip = body @ _tr(0, 0.1 * side, 0.92) @ _ry(a)
        parts.append(_limb(0.45, 0.07, leg_id, hip, (20 + side, 0, 0)))
        kneeT = hip @ _tr(0, 0, -0.45) @ _ry(-knee)
        parts.append(_limb(0.44, 0.055, leg_id, kneeT, (22 + side, 0, 0)))
        parts.append(rigid(box((-0.05, -0.05, -0.06), (0.2, 0.05, 0.0), ids()), kneeT @ _tr(0, 0, -0.44) @ _ry(knee - a), (24 + side, 0, 0)))
        sh = body @ _tr(0, 0.25 * side, 1.42) @ _ry(-0.7 * a)
        parts.append(_limb(0.3, 0.045, arm_id, sh, (30 + side, 0, 0)))
        el = sh @ _tr(0, 0, -0.3) @ _ry(-0.3 - 0.2 * abs(np.sin(phase)))
        parts.append(_limb(0.27, 0.04, arm_id, el, (32 + side, 0, 0)))
        parts.append(rigid(sphere((0, 0, 0), 0.05, ids()), el @ _tr(0, 0, -0.31), (34 + side, 0, 0)))
    return concat(parts)


def _swinging_arm(t: float, seed: int) -> Mesh:
    """A two-link arm on the small table, swinging at 0.5 Hz with a lagging elbow."""
    ids = _Ids(_DYNAMIC_ID + 100)
    base = _at(-1.9, 1.6, 0.7, -45.0)  # on the side table, swinging towards the room
    parts = [cylinder(base[:3, 3], base[:3, 3] + [0, 0, 0.1], 0.08, ids())]
    a = 0.8 * np.sin(2 * np.pi * 0.5 * t)
    b = 0.6 * np.sin(2 * np.pi * 0.5 * t - 0.8)
    flip = se3.make(Rotation.from_euler("x", np.pi).as_matrix(), np.zeros(3))  # limbs point up from the joint
    sh = base @ _tr(0, 0, 0.1) @ _ry(a) @ flip
    parts.append(_limb(0.4, 0.04, ids(), sh, (40, 0, 0)))
    el = sh @ _tr(0, 0, -0.4) @ _ry(b)
    parts.append(_limb(0.35, 0.03, ids(), el, (41, 0, 0)))
    return concat(parts)


def _moving_box(t: float, seed: int) -> Mesh:
    rng = np.random.default_rng([seed, 4])
    x = 0.9 + 0.6 * np.sin(2 * np.pi * 0.25 * t + rng.uniform(0, 2 * np.pi))
    T = _at(x, 0.95, 0.0, 15 * np.sin(2 * np.pi * 0.1 * t))
    local = box((-0.2, -0.15, 0), (0.2, 0.15, 0.35), _DYNAMIC_ID + 200)
    m = local.transformed(T)
    return Mesh(m.vertices, m.triangles, local.vertices + (50, 0, 0), m.obj)


def build_scene(kind: str, seed: int, t: float = 0.0) -> tuple[Mesh, Mesh]:
    """(static mesh, dynamic mesh at time t seconds), world frame. The dynamic mesh is empty for static scenes."""
    if kind == "structured":
        return _structured_static(seed), empty()
    if kind == "complex":
        return _complex_static(seed), empty()
    if kind == "dynamic":
        return _structured_static(seed), concat([_person(t, seed), _swinging_arm(t, seed), _moving_box(t, seed)])
    raise SparkError(f"unknown scene {kind!r} (choose {', '.join(SCENES)})", "--scene")
