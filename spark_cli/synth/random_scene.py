"""`--scene random`: a family of rooms, camera rigs and walkers drawn from one seed (docs/synthetic.md).

What the seed draws (each can be forced by a `synth.random_*` key, `any` = drawn):
    shape      box | L (a solid block fills one corner) | open (one wall missing, the floor runs on outside)
    size       floor 3.5-6.5 x 3-5.5 m, 2.4-3.2 m high
    symmetric  a bare box (no furniture), square half of the time: registrations related by the room's
               symmetries explain the depth equally well (drawn for 20% of seeds under `any`)
    texture    plain (every surface smooth and low-contrast, the walkers' clothes too) | mixed (plain walls, floor and ceiling,
               textured furniture) | textured (the layered spots of textures.py everywhere)
    furniture  0-7 items: tables with chairs and things on them, side tables, box stacks, shelves and cabinets
               against walls (none in a symmetric room)
    layout     ring (along the walls all around) | arc (along part of them) | facing (two opposite walls) |
               corners (at ceiling height, from the corners, looking down)
    cams       4-16 (synth.random_cams fixes it)
    people     0-2 walkers going back and forth on straight paths that keep clear of cameras and furniture

Cameras are checked on a coarse render of the static scene before anything is written: each must see mostly
valid depth (not a wall at 10 cm), stand clear of every surface, and the overlap graph (share of a camera's
points another camera sees at the same depth) must connect all cameras; a draw that fails is redrawn (the next
attempt of the same seed's generator, so the result stays deterministic). What was drawn goes to gt/scene.json.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from spark_cli.config import SynthConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.synth.layout import kinect_intrinsics
from spark_cli.synth.mesh import Mesh, box, concat, empty
from spark_cli.synth.render import make_rays
from spark_cli.synth.scenes import _DYNAMIC_ID, WALL, _at, _box_stack, _chair, _Ids, _shelf, _table, _tabletop_things, walker
from spark_cli.synth.textures import PLAIN

SHAPES = ("box", "L", "open")
TEXTURES = ("plain", "mixed", "textured")
LAYOUTS = ("ring", "arc", "facing", "corners")
PEOPLE = ("none", "walking")
CHOICES = {"random_shape": SHAPES, "random_texture": TEXTURES, "random_layout": LAYOUTS, "random_people": PEOPLE,
           "random_symmetric": ("yes", "no")}
CAMS = (4, 16)  # camera count drawn in this range (inclusive)
ATTEMPTS = 40  # redraws before giving up (a seed needs 1-3 in practice)
# Camera checks on a CHECK_W x CHECK_H render (the Kinect intrinsics scaled down).
CHECK_W, CHECK_H = 80, 60
RANGE = (0.4, 5.0)  # metres the Kinect v1 measures
MIN_VALID = 0.5  # share of a camera's pixels with depth in RANGE
MAX_NEAR = 0.05  # share of pixels nearer than NEAR_M (a camera facing a wall or a shelf up close)
NEAR_M = 0.7
MIN_MEDIAN_M = 1.2  # median valid depth
CLEARANCE_M = 0.25  # camera centre to the nearest surface
OVERLAP_MIN = 0.2  # an overlap-graph edge: both cameras see >= 20% of each other's points at the same depth
OVERLAP_TOL = (0.05, 0.02)  # same depth: within 5 cm + 2% of z


@dataclass
class RandomScene:
    static: Mesh
    poses: np.ndarray  # (N,4,4) T_world_cam
    walkers: list = field(default_factory=list)  # walker() arguments after t: (a, b, speed, phase0, first_id)
    params: dict = field(default_factory=dict)  # what was drawn (JSON-able), written to gt/scene.json

    def dynamic(self, t: float) -> Mesh:
        return concat([walker(t, *w) for w in self.walkers]) if self.walkers else empty()


@dataclass
class _Room:
    X: float  # half extents of the bounding box, metres
    Y: float
    Z: float  # height
    shape: str
    block: tuple | None = None  # L: (x0, x1, y0, y1) of the solid corner block
    open_wall: str | None = None  # open: which wall is missing ('x-', 'x+', 'y-', 'y+')

    def polygon(self, m: float) -> np.ndarray:
        """(K,2) the free floor's outline inset by m, counter-clockwise, first vertex a corner."""
        X, Y = self.X - m, self.Y - m
        if self.block is None:
            return np.array([(-X, -Y), (X, -Y), (X, Y), (-X, Y)])
        x0, x1, y0, y1 = self.block
        sx, sy = (1 if x1 >= self.X else -1), (1 if y1 >= self.Y else -1)
        bx, by = self.X - (x1 - x0) - m, self.Y - (y1 - y0) - m  # the inner corner, inset (block in the +x,+y corner)
        pts = np.array([(-X, -Y), (X, -Y), (X, by), (bx, by), (bx, Y), (-X, Y)]) * [sx, sy]  # mirrored to its corner
        return pts if sx * sy > 0 else pts[::-1]  # counter-clockwise either way

    def inside(self, xy: np.ndarray, m: float) -> np.ndarray:
        """(M,) bool: points (M,2) at least m inside the free floor."""
        xy = np.atleast_2d(xy)
        ok = (np.abs(xy[:, 0]) <= self.X - m) & (np.abs(xy[:, 1]) <= self.Y - m)
        if self.block is not None:
            x0, x1, y0, y1 = self.block
            ok &= ~((xy[:, 0] > x0 - m) & (xy[:, 0] < x1 + m) & (xy[:, 1] > y0 - m) & (xy[:, 1] < y1 + m))
        return ok

    def centroid(self) -> np.ndarray:
        if self.block is None:
            return np.zeros(2)
        x0, x1, y0, y1 = self.block
        a_box, a_blk = 4 * self.X * self.Y, (x1 - x0) * (y1 - y0)
        return -np.array([(x0 + x1) / 2, (y0 + y1) / 2]) * a_blk / (a_box - a_blk)

    def walls(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Wall segments (floor outline edges) a shelf can stand against: not the open side."""
        P = self.polygon(0.0)
        segs = [(P[i], P[(i + 1) % len(P)]) for i in range(len(P))]
        if self.open_wall:
            axis, sign = "xy".index(self.open_wall[0]), 1 if self.open_wall[1] == "+" else -1
            lim = (self.X, self.Y)[axis]
            segs = [(a, b) for a, b in segs if not (abs(a[axis] - sign * lim) < 1e-9 and abs(b[axis] - sign * lim) < 1e-9)]
        return segs


def _pick(rng: np.random.Generator, forced: str, options: tuple, p=None) -> str:
    draw = options[rng.choice(len(options), p=p)]  # always drawn, so a forced choice leaves the rest unchanged
    return draw if forced == "any" else forced


def check(cfg: SynthConfig) -> None:
    for key, options in CHOICES.items():
        v = getattr(cfg, key)
        if v != "any" and v not in options:
            raise SparkError(f"must be any or one of {', '.join(options)}, got {v!r}", f"synth.{key}")
    if cfg.random_symmetric == "yes" and cfg.random_shape not in ("any", "box"):
        raise SparkError(f"a symmetric room is a bare box: synth.random_shape {cfg.random_shape!r} contradicts it", "synth.random_symmetric")
    if cfg.random_cams and not CAMS[0] // 2 <= cfg.random_cams <= 64:
        raise SparkError(f"must be 0 (drawn {CAMS[0]}-{CAMS[1]}) or 2-64, got {cfg.random_cams}", "synth.random_cams")


def build(cfg: SynthConfig) -> RandomScene:
    """The random scene of cfg.seed under cfg's random_* choices (deterministic; cached per configuration)."""
    check(cfg)
    return _build(cfg.seed, cfg.random_shape, cfg.random_texture, cfg.random_layout, cfg.random_people, cfg.random_symmetric,
                  cfg.random_cams)


@functools.lru_cache(maxsize=4)
def _build(seed, shape, texture, layout, people, symmetric, n_cams) -> RandomScene:
    rng = np.random.default_rng([seed, 40])
    failures: list[str] = []
    for attempt in range(ATTEMPTS):
        scene, why = _draw(rng, shape, texture, layout, people, symmetric, n_cams)
        if why is None:
            scene.params.update(seed=seed, attempts=attempt + 1, rejected=failures)
            return scene
        failures.append(why)
    raise SparkError(f"no valid camera layout in {ATTEMPTS} draws (last: {failures[-1]}); try another seed or layout", "--seed")


def _draw(rng, shape, texture, layout, people, symmetric, n_cams) -> tuple[RandomScene | None, str | None]:
    sym = _pick(rng, symmetric, ("yes", "no"), p=(0.2, 0.8))
    if shape not in ("any", "box"):
        sym = "no"
    shape = "box" if sym == "yes" else _pick(rng, shape, SHAPES, p=(0.45, 0.3, 0.25))
    texture = _pick(rng, texture, TEXTURES, p=(0.35, 0.25, 0.4))
    layout = _pick(rng, layout, LAYOUTS)
    people = _pick(rng, people, PEOPLE, p=(0.4, 0.6))
    n = n_cams or int(rng.integers(CAMS[0], CAMS[1] + 1))
    Lx, Ly, Lz = rng.uniform(3.5, 6.5), rng.uniform(3.0, 5.5), rng.uniform(2.4, 3.2)
    if sym == "yes" and rng.uniform() < 0.5:
        Ly = Lx = min(Lx, 5.5)  # square
    room = _Room(Lx / 2, Ly / 2, Lz, shape)
    if shape == "L":
        sx, sy = rng.choice([-1, 1], size=2)
        a, b = rng.uniform(0.3, 0.45) * Lx, rng.uniform(0.3, 0.45) * Ly
        x0, x1 = (room.X - a, room.X) if sx > 0 else (-room.X, -room.X + a)
        y0, y1 = (room.Y - b, room.Y) if sy > 0 else (-room.Y, -room.Y + b)
        room.block = (float(x0), float(x1), float(y0), float(y1))
    elif shape == "open":
        room.open_wall = str(rng.choice(["x-", "x+", "y-", "y+"]))

    wall_ids = _Ids(PLAIN if texture in ("plain", "mixed") else 0)
    furn_ids = _Ids(PLAIN + 10_000 if texture == "plain" else 10_000)
    parts = _shell(room, wall_ids)
    poses = _cameras(rng, room, layout, n)
    cam_xy = poses[:, :2, 3]
    walkers, paths = [], []
    for k in range(int(rng.integers(1, 3)) if people == "walking" else 0):
        seg = _path(rng, room, cam_xy, paths)
        if seg is None:
            return None, "no walking path clear of the cameras"
        paths.append(seg)
        walkers.append((tuple(map(float, seg[0])), tuple(map(float, seg[1])), float(rng.uniform(0.5, 1.0)), float(rng.uniform()),
                        (PLAIN if texture == "plain" else 0) + _DYNAMIC_ID + 300 * k))  # plain rooms: plain clothes too
    furniture = [] if sym == "yes" else _furnish(rng, room, furn_ids, cam_xy, paths, parts)
    static = concat(parts)
    why, overlap = _check_cameras(static, poses)
    if why is not None:
        return None, f"{layout}: {why}"
    params = {
        "scene": "random", "shape": shape, "room_m": [round(Lx, 3), round(Ly, 3), round(Lz, 3)],
        "block_m": None if room.block is None else [round(v, 3) for v in room.block], "open_wall": room.open_wall,
        "symmetric": sym == "yes", "texture": texture, "furniture": furniture, "layout": layout, "cams": n,
        "people": [{"from": list(w[0]), "to": list(w[1]), "speed_mps": round(w[2], 3)} for w in walkers],
        "overlap": np.round(overlap, 3).tolist(),
    }
    return RandomScene(static, poses, walkers, params), None


def _shell(room: _Room, ids: _Ids) -> list[Mesh]:
    """Floor, ceiling, the walls (less the open one), and the L's solid corner block."""
    X, Y, Z, w = room.X, room.Y, room.Z, WALL
    out = 1.5 if room.open_wall else 0.0  # the floor runs on past the open side
    fl = [-X - w, -Y - w, X + w, Y + w]
    if room.open_wall:
        axis, sign = "xy".index(room.open_wall[0]), room.open_wall[1] == "+"
        fl[axis + (2 if sign else 0)] += out if sign else -out
    parts = [box((fl[0], fl[1], -w), (fl[2], fl[3], 0.0), ids()), box((-X - w, -Y - w, Z), (X + w, Y + w, Z + w), ids())]
    walls = {"y-": ((-X - w, -Y - w, 0), (X + w, -Y, Z)), "y+": ((-X - w, Y, 0), (X + w, Y + w, Z)),
             "x-": ((-X - w, -Y, 0), (-X, Y, Z)), "x+": ((X, -Y, 0), (X + w, Y, Z))}
    parts += [box(lo, hi, ids()) for name, (lo, hi) in walls.items() if name != room.open_wall]
    if room.block is not None:
        x0, x1, y0, y1 = room.block
        parts.append(box((x0, y0, 0), (x1, y1, Z), ids()))
    return parts


def _perimeter(P: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(M,2) points at arc lengths s along the closed polygon P."""
    edges = np.roll(P, -1, 0) - P
    lens = np.linalg.norm(edges, axis=1)
    cum = np.concatenate([[0], np.cumsum(lens)])
    s = np.mod(s, cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(P) - 1)
    d = edges[k] / lens[k, None]
    return P[k] + d * (s - cum[k])[:, None]


def _cameras(rng, room: _Room, layout: str, n: int) -> np.ndarray:
    """(n,4,4) T_world_cam of the layout, ordered so that consecutive cameras are neighbours."""
    m = rng.uniform(0.35, 0.6)  # distance from the walls
    P = room.polygon(m)
    total = np.linalg.norm(np.roll(P, -1, 0) - P, axis=1).sum()
    c = room.centroid()
    if layout in ("ring", "arc"):
        span = total if layout == "ring" else rng.uniform(0.3, 0.55) * total
        step = span / n if layout == "ring" else span / max(n - 1, 1)
        s = rng.uniform(0, total) + step * (np.arange(n) + rng.uniform(-0.08, 0.08, n))
        xy = _perimeter(P, s)
        z = rng.uniform(1.2, 2.0, n)
    elif layout == "facing":
        axis = int(rng.integers(2))  # cameras on the two walls normal to this axis
        lim = (room.X, room.Y)[axis] - m
        along = (room.Y, room.X)[axis] - 0.6
        na = (n + 1) // 2
        xy = []
        for side, cnt in ((-1, na), (1, n - na)):
            t = np.linspace(-along, along, cnt) if cnt > 1 else np.array([rng.uniform(-0.3, 0.3) * along])
            t = t + rng.uniform(-0.1, 0.1, cnt)
            pts = np.zeros((cnt, 2))
            pts[:, axis], pts[:, 1 - axis] = side * lim, t
            xy.append(pts if side < 0 else pts[::-1])
        xy = np.concatenate(xy)
        xy = np.array([p if room.inside(p, m - 1e-6)[0] else _nearest_inside(room, p, m) for p in xy])
        z = rng.uniform(1.2, 2.0, n)
    else:  # corners: first the outline's corners, then the longest gaps halved
        s_corner = np.concatenate([[0], np.cumsum(np.linalg.norm(np.roll(P, -1, 0) - P, axis=1))[:-1]])
        if n <= len(P):
            s = s_corner[np.round(np.linspace(0, len(P), n, endpoint=False)).astype(int)]
        else:
            s = list(s_corner)
            while len(s) < n:
                ss = np.sort(s)
                gaps = np.diff(np.append(ss, ss[0] + total))
                g = int(np.argmax(gaps))
                s.append(ss[g] + gaps[g] / 2)
            s = np.sort(np.mod(s, total))
        xy = _perimeter(P, np.asarray(s) + rng.uniform(-0.05, 0.05, n))
        z = room.Z - rng.uniform(0.3, 0.45, n)
    poses = np.zeros((n, 4, 4))
    for i in range(n):
        eye = np.array([xy[i][0], xy[i][1], z[i]])
        if layout == "facing":  # across the room, converging a little towards the middle
            tgt_xy = c + 0.35 * (xy[i] - c) * _along_mask(room, xy[i]) + rng.uniform(-0.3, 0.3, 2)
            target = np.append(tgt_xy, rng.uniform(0.6, 1.1))
        else:
            target = np.append(c + rng.uniform(-0.3, 0.3, 2), rng.uniform(0.4, 0.8) if layout == "corners" else rng.uniform(0.6, 1.1))
        T = se3.look_at(eye, target)
        T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", rng.uniform(-3, 3), degrees=True).as_matrix()
        poses[i] = T
    return poses


def _along_mask(room: _Room, xy: np.ndarray) -> np.ndarray:
    """For a camera on a wall: 1 along that wall, 0 across it (it looks straight across, converging a bit)."""
    across = int(np.argmax(np.abs(xy) / [room.X, room.Y]))
    mask = np.ones(2)
    mask[across] = 0.0
    return mask


def _nearest_inside(room: _Room, p: np.ndarray, m: float) -> np.ndarray:
    """A facing-wall camera that would stand in the L's block: moved along its wall until it is free."""
    for d in np.linspace(0, 2 * max(room.X, room.Y), 80):
        for q in (p + [d, 0], p - [d, 0], p + [0, d], p - [0, d]):
            if room.inside(q, m - 1e-6)[0]:
                return q
    return p


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (M,2) to segment ab."""
    d = b - a
    t = np.clip(((p - a) @ d) / max(d @ d, 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def _path(rng, room: _Room, cam_xy: np.ndarray, paths: list) -> tuple | None:
    """A straight walk 1.2-3.5 m long inside the room, >= 0.8 m from every camera and 0.7 m from other walks."""
    for _ in range(200):
        a = rng.uniform([-room.X, -room.Y], [room.X, room.Y])
        ang = rng.uniform(0, 2 * np.pi)
        b = a + rng.uniform(1.2, 3.5) * np.array([np.cos(ang), np.sin(ang)])
        line = a + np.linspace(0, 1, 12)[:, None] * (b - a)
        if not room.inside(line, 0.6).all() or (_seg_dist(cam_xy, a, b) < 0.8).any():
            continue
        if any((_seg_dist(line, *q) < 0.7).any() for q in paths):
            continue
        return a, b
    return None


_FURNITURE = ("table", "side_table", "boxes", "shelf", "cabinet")
_RADIUS = {"table": 1.25, "side_table": 0.5, "boxes": 0.4, "shelf": 0.55, "cabinet": 0.5}  # 2-D footprint, m


def _furnish(rng, room: _Room, ids: _Ids, cam_xy: np.ndarray, paths: list, parts: list) -> list[dict]:
    """Place 0-7 items (appended to parts) clear of cameras, walks and each other; returns what was placed."""
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    walls = room.walls()
    for _ in range(int(rng.integers(0, 8))):
        kind = _FURNITURE[int(rng.choice(len(_FURNITURE), p=(0.2, 0.2, 0.3, 0.15, 0.15)))]
        r = _RADIUS[kind]
        for _ in range(30):
            if kind in ("shelf", "cabinet"):  # against a wall, facing into the room
                a, b = walls[int(rng.integers(len(walls)))]
                d = (b - a) / np.linalg.norm(b - a)
                xy = a + (b - a) * rng.uniform(0.15, 0.85) + np.array([-d[1], d[0]]) * 0.17
                yaw = float(np.degrees(np.arctan2(d[1], d[0])))
                ok = room.inside(xy, 0.1)[0]
            else:
                xy = rng.uniform([-room.X, -room.Y], [room.X, room.Y])
                yaw = float(rng.uniform(0, 360))
                ok = room.inside(xy, r)[0]
            ok = ok and (np.linalg.norm(cam_xy - xy, axis=1) >= r + 0.6).all()
            ok = ok and all(_seg_dist(xy[None], *q)[0] >= r + 0.45 for q in paths)
            ok = ok and all(np.linalg.norm(xy - p) >= r + q for p, q in placed)
            if ok:
                break
        else:
            continue
        T = _at(xy[0], xy[1], yaw_deg=yaw)
        if kind == "table":
            parts += _table(ids, T) + _tabletop_things(ids, rng, T, 0.75)
            for sx in (-1, 1):  # chairs on the long sides
                for yy in (-0.25, 0.3):
                    p = T[:3, :3] @ np.array([sx * 0.9, yy, 0]) + T[:3, 3]
                    parts += _chair(ids, _at(p[0], p[1], yaw_deg=yaw + (90 if sx < 0 else -90) + rng.uniform(-20, 20)))
        elif kind == "side_table":
            parts += _table(ids, T, size=(0.8, 0.6), height=0.7) + _tabletop_things(ids, rng, T, 0.7, half=(0.3, 0.2))
        elif kind == "boxes":
            parts += _box_stack(ids, rng, xy[0], xy[1])
        elif kind == "shelf":
            parts += _shelf(ids(), T)
        else:
            h = rng.uniform(0.8, 1.3)
            parts.append(box((-0.45, -0.15, 0), (0.45, 0.15, h), ids(), T))
        placed.append((xy, r))
        out.append({"kind": kind, "xy": [round(float(v), 3) for v in xy], "yaw_deg": round(yaw, 1)})
    return out


def _check_cameras(static: Mesh, poses: np.ndarray) -> tuple[str | None, np.ndarray]:
    """Why the cameras are unusable (None if fine), and the (N,N) overlap matrix of a coarse noise-free render."""
    n = len(poses)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(static.vertices.astype(np.float32)), o3d.core.Tensor(static.triangles.astype(np.uint32)))
    clear = scene.compute_distance(o3d.core.Tensor(poses[:, :3, 3].astype(np.float32))).numpy()
    K = kinect_intrinsics(CHECK_W, CHECK_H).K
    rays = make_rays(poses, K, CHECK_H, CHECK_W)
    t = scene.cast_rays(o3d.core.Tensor.from_numpy(rays.numpy()))["t_hit"].numpy()  # z-depth (rays have z = 1)
    z = np.where(np.isfinite(t), t, 0.0)
    valid = (z >= RANGE[0]) & (z <= RANGE[1])
    overlap = _overlap(z, valid, poses, K)
    for i in range(n):
        zi = z[i][valid[i]]
        if clear[i] < CLEARANCE_M:
            return f"camera {i} {clear[i]:.2f} m from a surface", overlap
        if valid[i].mean() < MIN_VALID or (z[i][z[i] > 0] < NEAR_M).mean() > MAX_NEAR or np.median(zi) < MIN_MEDIAN_M:
            near = (z[i][z[i] > 0] < NEAR_M).mean()
            med = np.median(zi) if len(zi) else 0.0
            return f"camera {i} sees too little of the room (valid {valid[i].mean():.0%}, {near:.0%} nearer than {NEAR_M} m, median {med:.2f} m)", overlap
    A = np.minimum(overlap, overlap.T) >= OVERLAP_MIN
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.flatnonzero(A[i]):
            if j not in seen:
                seen.add(int(j))
                todo.append(int(j))
    if len(seen) < n:
        return f"camera {' '.join(map(str, sorted(set(range(n)) - seen)))} not connected to camera 0 by overlaps >= {OVERLAP_MIN:.0%}", overlap
    return None, overlap


def overlap_matrix(depth: np.ndarray, poses: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,N): share of camera i's valid pixels (depth (N,H,W), metres, 0 = none) that camera j sees at the same
    depth (within OVERLAP_TOL). Vectorized over pixels; the pair loop is N^2 small matrix products."""
    return _overlap(depth, depth > 0, poses, K)


def _overlap(z: np.ndarray, valid: np.ndarray, poses: np.ndarray, K: np.ndarray) -> np.ndarray:
    n, H, W = z.shape
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    out = np.eye(n)
    for i in range(n):
        pc = rays[valid[i]] * z[i][valid[i], None]
        if not len(pc):
            continue
        pw = se3.apply(poses[i], pc)
        for j in range(n):
            if j == i:
                continue
            q = se3.apply(se3.inverse(poses[j]), pw)
            front = q[:, 2] > 1e-3
            uj = np.round(K[0, 0] * q[:, 0] / np.where(front, q[:, 2], 1) + K[0, 2]).astype(int)
            vj = np.round(K[1, 1] * q[:, 1] / np.where(front, q[:, 2], 1) + K[1, 2]).astype(int)
            inb = front & (uj >= 0) & (uj < W) & (vj >= 0) & (vj < H)
            zj = np.zeros(len(q))
            zj[inb] = z[j][vj[inb], uj[inb]]
            same = inb & valid[j][np.clip(vj, 0, H - 1), np.clip(uj, 0, W - 1)] & (np.abs(zj - q[:, 2]) < OVERLAP_TOL[0] + OVERLAP_TOL[1] * q[:, 2])
            out[i, j] = same.mean()
    return out


def describe(rig) -> str:
    """One line of what a random rig's gt/scene.json says was drawn."""
    p = json.loads((Path(rig) / "gt" / "scene.json").read_text())
    room = "x".join(f"{v:g}" for v in p["room_m"])
    return (f"{p['shape']} room {room} m{' (symmetric, bare)' if p['symmetric'] else ''}, {p['texture']} texture, "
            f"{len(p['furniture'])} furniture, {p['layout']} layout, {p['cams']} cameras, {len(p['people'])} walking")
