"""Pose proposals from the planes of a room (walls, floor, ceiling, table tops): what plain walls still offer.

FPFH features are alike everywhere on a plane, so the depth-only registration of calib/priors.py finds no
matches in a bare room. Its large planes are still there: each camera's people-free background cloud is split
into up to `plane_max` planes (RANSAC, `plane_dist` inlier distance, each >= `plane_min_share` of the points),
a plane stored as (n, d) with n . x + d = 0 in the camera frame and n pointing towards the camera (d > 0: every
camera sees a room from inside, so the same wall has the same orientation in every camera that sees it).

Camera j onto camera i: each ordered pair of non-parallel planes of j (normals `plane_min_angle`..180 - that
apart) matched with each pair of i at the same angle (within `plane_angle_tol`) fixes the rotation (both
normals and their cross product, Kabsch); every plane of j whose turned normal meets one of i's joins the
consensus. Translation: n_i . t = d_j - d_i per matched plane, least squares. Three independent normals fix
it; two (a wall and the floor) leave the slide along their intersection free: that coordinate comes from the
people both cameras see in the same frames (median offset of the blob centroids along the free direction, a
person seen from two sides is 10-20 cm apart in depth, which a slide along a wall seen face-on is not), or, with
nobody walking, stays at the least-squares minimum-norm point (the pin test of calib/place.py then reports the camera as
not pinned down rather than trusting that guess). A room lines up under many of these (a box under each quarter
turn): all distinct hypotheses go to the verification (calib/verify.py), which decides.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from spark_cli.calib.priors import Cloud
from spark_cli.config import CalibConfig

_PAIRINGS = 8  # plane pairings tried per rotation (parallel planes matched to each other)


@dataclass
class Plane:
    n: np.ndarray  # (3,) unit normal towards the camera
    d: float  # metres: n . x + d = 0, d > 0 (the camera's distance to the plane)
    share: float  # of the cloud's points


def segment(pc, dist: float, seed: int, iterations: int = 1000):
    """Open3D's RANSAC plane fit (model, inlier indices), reproducible: seeded, and on one thread. Its iterations run
    in parallel, drawing from one shared generator and stopping early by a confidence test, so with several threads
    which samples a run tried depended on the scheduling: the same cloud gave planes 0.3 deg apart from run to run
    (plain-people seed 0's cam01), and the placement downstream differed by up to 2 mm and one camera. 1000 iterations:
    300 on one thread placed plain-people seed 28's cam04 a quarter turn off (flagged uncertain)."""
    import open3d as o3d

    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        o3d.utility.random.seed(seed)
        return pc.segment_plane(dist, 3, iterations)
    finally:
        o3d.utility.set_max_threads(threads)


def extract(cloud: Cloud, cfg: CalibConfig) -> list[Plane]:
    """The largest planes of a (background) cloud, largest first."""
    pc = cloud.pc
    n0 = max(len(pc.points), 1)
    out: list[Plane] = []
    while len(out) < cfg.plane_max and len(pc.points) >= max(3, cfg.plane_min_share * n0):
        m, idx = segment(pc, cfg.plane_dist, cfg.seed + len(out))
        if len(idx) < cfg.plane_min_share * n0:
            break
        n, d = np.asarray(m[:3], np.float64), float(m[3])
        s = np.linalg.norm(n)
        n, d = (n / s, d / s) if d / s > 0 else (-n / s, -d / s)
        out.append(Plane(n, d, len(idx) / n0))
        pc = pc.select_by_index(idx, invert=True)
    return out


def _rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """R with R a_m ~ b_m for the rows of a, b (M,3) (Kabsch without translation)."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _unit(v: np.ndarray) -> np.ndarray:
    return v / (np.linalg.norm(v) + 1e-12)


@dataclass
class Hypothesis:
    T: np.ndarray  # (4,4) T_ij (camera j's frame into camera i's)
    free: np.ndarray | None  # unit direction (camera i's frame) the planes leave free, None when fixed
    support: float  # shares of j's planes that match one of i's under T


def floor(planes: list[Plane], blobs: list, cfg: CalibConfig) -> Plane | None:
    """The plane the people walk on: facing up their principal axes (within 50 deg: the axes are 5-30 deg noisy),
    with the blobs' centroids a person's half height above it (0.3-1.5 m, median); the largest such. Its normal is
    the camera's up to ~0.2 deg (measured on 80 synth cameras) where the blob axes are not."""
    bl = [b for fr in blobs for b in fr]
    if not bl:
        return None
    a = _unit(np.mean([b[1] - b[0] for b in bl], 0))
    best = None
    for p in planes:
        if p.n @ a < np.cos(np.radians(50)):
            continue
        h = float(np.median([p.n @ b[0] + p.d for b in bl]))
        if 0.3 < h < 1.5 and (best is None or p.share > best.share):
            best = p
    return best


def hypotheses(Pi: list[Plane], Pj: list[Plane], cfg: CalibConfig, fi: Plane | None = None, fj: Plane | None = None) -> list[Hypothesis]:
    """Distinct T_ij from matched plane pairs, best supported first. With both cameras' floors (`floor`) known,
    only the pairs that match floor to floor (a box room's walls and floor are all at right angles: without it,
    a turn putting the floor onto a wall fits the planes as well)."""
    tol = np.cos(np.radians(cfg.plane_angle_tol))
    lo, hi = np.cos(np.radians(cfg.plane_min_angle)), np.cos(np.radians(180 - cfg.plane_min_angle))
    out: list[Hypothesis] = []
    seen: list[np.ndarray] = []
    known = fi is not None and fj is not None
    for a in range(len(Pj)):
        for b in range(len(Pj)):
            cj = Pj[a].n @ Pj[b].n
            if a == b or not hi < cj < lo or (known and Pj[a] is not fj):
                continue
            for c in range(len(Pi)):
                for e in range(len(Pi)):
                    if known and Pi[c] is not fi:
                        continue
                    if c == e or abs(np.degrees(np.arccos(np.clip(Pi[c].n @ Pi[e].n, -1, 1)) - np.arccos(np.clip(cj, -1, 1)))) > cfg.plane_angle_tol:
                        continue
                    src = np.stack([Pj[a].n, Pj[b].n, _unit(np.cross(Pj[a].n, Pj[b].n))])
                    dst = np.stack([Pi[c].n, Pi[e].n, _unit(np.cross(Pi[c].n, Pi[e].n))])
                    R = _rotation(src, dst)
                    if any(np.linalg.norm(R - S) < 0.05 for S in seen):  # the same turn from another pair
                        continue
                    seen.append(R)
                    out += _translate(R, Pi, Pj, tol)
    out.sort(key=lambda h: -h.support)
    return out[: cfg.plane_hypotheses]


def _translate(R: np.ndarray, Pi: list[Plane], Pj: list[Plane], tol: float) -> list[Hypothesis]:
    """t from every plane of j that meets one of i's under R (n_i . t = d_j - d_i); the free direction when the
    matched normals span only two dimensions. Where several of i's planes are parallel to one of j's (a wall
    and a cabinet front 30 cm before it, the two walls of an L), each pairing is a hypothesis of its own (taking
    the best-aligned one put seed 23's camera 33 cm off): at most _PAIRINGS, the consistent ones (rms of the
    over-determined rows <= 5 cm) first here; `hypotheses` then orders all rotations' by support alone."""
    opts = []
    for pj in Pj:
        n = R @ pj.n
        near = sorted((p for p in Pi if p.n @ n >= tol), key=lambda p: -(p.n @ n))[:3]
        if near:
            opts.append([(p.n, pj.d - p.d, np.sqrt(min(pj.share, p.share)), min(pj.share, p.share)) for p in near])
    if len(opts) < 2:
        return []
    out = []
    for combo in itertools.islice(itertools.product(*opts), _PAIRINGS):
        A, b = np.array([c[0] for c in combo]), np.array([c[1] for c in combo])
        W = np.array([c[2] for c in combo])
        U, s, Vt = np.linalg.svd(A * W[:, None], full_matrices=True)
        if s[1] < 0.3 * s[0]:  # only parallel planes matched: two directions free
            continue
        free = None if len(s) > 2 and s[2] > 0.3 * s[0] else Vt[2]
        t = np.linalg.lstsq(A * W[:, None], b * W, rcond=None)[0]  # minimum norm: t . free = 0 when free
        rms = float(np.sqrt(np.mean((A @ t - b) ** 2)))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        out.append((rms > 0.05, -sum(c[3] for c in combo), Hypothesis(T, free, sum(c[3] for c in combo))))
    out.sort(key=lambda x: x[:2])
    return [h for *_, h in out]


def slide(h: Hypothesis, bi: list, bj: list, cfg: CalibConfig) -> np.ndarray:
    """T_ij with the free coordinate set from people blobs (per frame: camera i's and j's blob centroids, in each
    camera's frame): the median offset along the free direction of the same-frame pairs that agree across it
    (within people_gate); without any, the hypothesis as it is."""
    if h.free is None:
        return h.T
    e = h.free
    offs = []
    for fi, fj in zip(bi, bj):
        for ci, _ in fi:
            for cj, _ in fj:
                x = h.T[:3, :3] @ cj + h.T[:3, 3]
                r = ci - x
                if np.linalg.norm(r - (r @ e) * e) < cfg.people_gate:
                    offs.append(r @ e)
    if not offs:
        return h.T
    T = h.T.copy()
    T[:3, 3] += float(np.median(offs)) * e
    return T



def snap(X: np.ndarray, fk: Plane, Tj: np.ndarray, fj: Plane) -> np.ndarray:
    """Pose X of camera k (common frame) turned about its centre by the least rotation that lays its floor `fk`
    onto partner j's floor `fj` (j at Tj), then moved along the up axis to the same height: the floor fixes two
    rotations and the height to ~0.2 deg / 1 cm, better than any proposal that does not see it (people tracks:
    2-5 deg)."""
    a, b = X[:3, :3] @ fk.n, Tj[:3, :3] @ fj.n
    v, c = np.cross(a, b), float(a @ b)
    if c < 0.5:  # more than 60 deg apart: not the same floor under this pose, nothing to snap
        return X
    V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    Y = X.copy()
    Y[:3, :3] = (np.eye(3) + V + V @ V / (1.0 + c)) @ X[:3, :3]
    d_j = fj.d - b @ Tj[:3, 3]  # j's floor in the common frame: b . x + d_j = 0
    Y[:3, 3] += (fk.d - b @ Y[:3, 3] - d_j) * b
    return Y
