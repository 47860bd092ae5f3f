"""Triangle meshes built from primitives (numpy), with per-vertex texture coordinates and per-face object ids.

`tex` is the point in "texture space" of every vertex: for static geometry it is the world position, for a moving
part it is the part's rest-pose position, so the procedural texture sticks to the surface as the part moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (V,3) float64 world, metres
    triangles: np.ndarray  # (F,3) int64
    tex: np.ndarray  # (V,3) float64 texture-space coordinates
    obj: np.ndarray  # (F,) int64 object id (picks the base color)

    @property
    def n_faces(self) -> int:
        return len(self.triangles)

    def transformed(self, T: np.ndarray) -> "Mesh":
        """Rigidly moved copy; the texture coordinates move with it (they stay in the rest pose)."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return Mesh(v, self.triangles, self.tex, self.obj)

    def to_open3d(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        return m

    def save_ply(self, path: Path) -> None:
        """Binary little-endian PLY written by hand: byte-identical for identical meshes (no tool banner, no time)."""
        v = np.ascontiguousarray(self.vertices, dtype="<f4")
        f = np.empty(len(self.triangles), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        f["n"] = 3
        f["i"] = self.triangles
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
        )
        with open(path, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(v.tobytes())
            fh.write(f.tobytes())


def empty() -> Mesh:
    return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))


def concat(meshes: list[Mesh]) -> Mesh:
    meshes = [m for m in meshes if m.n_faces]
    if not meshes:
        return empty()
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offs)]),
        np.concatenate([m.tex for m in meshes]),
        np.concatenate([m.obj for m in meshes]),
    )


def _finish(v: np.ndarray, tri, obj: int, T: np.ndarray | None) -> Mesh:
    tri = np.asarray(tri, dtype=np.int64)
    if T is not None:
        v = v @ T[:3, :3].T + T[:3, 3]
    return Mesh(v, tri, v.copy(), np.full(len(tri), obj, dtype=np.int64))


def box(lo, hi, obj: int, T: np.ndarray | None = None) -> Mesh:
    """Axis-aligned box [lo, hi] (then moved by T). 24 vertices: faces do not share vertices."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    corners = lo + c * (hi - lo)
    # Each face as 4 corner indices (bit x<<2 | y<<1 | z), wound outward.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    v = np.concatenate([corners[list(q)] for q in quads])
    tri = []
    for k in range(6):
        b = 4 * k
        tri += [(b, b + 1, b + 2), (b, b + 2, b + 3)]
    return _finish(v, tri, obj, T)


def cylinder(p0, p1, radius: float, obj: int, segments: int = 20, caps: bool = True) -> Mesh:
    """Cylinder between points p0 and p1 (any direction)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    a = axis / length
    ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, ref)
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = radius * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w)
    v = np.concatenate([p0 + ring, p1 + ring, [p0, p1]])
    s = segments
    tri = []
    for i in range(s):
        j = (i + 1) % s
        tri += [(i, j, s + j), (i, s + j, s + i)]
        if caps:
            tri += [(2 * s, j, i), (2 * s + 1, s + i, s + j)]
    return _finish(v, tri, obj, None)


def ellipsoid(center, radii, obj: int, n_lat: int = 12, n_lon: int = 20, R: np.ndarray | None = None) -> Mesh:
    """UV ellipsoid (a sphere when the radii are equal), optionally rotated by R about its centre."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    pts = np.stack([st * np.cos(ph), st * np.sin(ph), np.broadcast_to(ct, (len(th), n_lon))], -1).reshape(-1, 3)
    pts = np.concatenate([[[0, 0, 1.0]], pts, [[0, 0, -1.0]]]) * np.asarray(radii, float)
    if R is not None:
        pts = pts @ np.asarray(R).T
    v = pts + np.asarray(center, float)
    last = len(v) - 1
    tri = []
    for j in range(n_lon):
        k = (j + 1) % n_lon
        tri.append((0, 1 + j, 1 + k))
        base = 1 + (n_lat - 2) * n_lon
        tri.append((last, base + k, base + j))
    for i in range(n_lat - 2):
        for j in range(n_lon):
            k = (j + 1) % n_lon
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + k
            c, d = a + n_lon, b + n_lon
            tri += [(a, c, d), (a, d, b)]
    return _finish(v, tri, obj, None)


def sphere(center, r: float, obj: int, **kw) -> Mesh:
    return ellipsoid(center, (r, r, r), obj, **kw)
