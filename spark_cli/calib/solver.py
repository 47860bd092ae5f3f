"""Joint refinement of all camera poses, Eq. 8: argmin L_net + lambda L_geo + mu L_temp.

Unknowns: one 6-vector x_k = [rotation vector (rad), translation (m)] per free camera, a *left* increment
around the current estimate, T_k = [R(w_k) | v_k] T0_k, in the reference camera's frame (the gauge: the
reference camera has no unknowns). Every residual is divided by its own noise scale, so all terms are
unitless and the robust loss (huber, f_scale = robust_k) acts at robust_k standard deviations.

L_net  (Eq. 6): prior pull, e_k = log(T_k T_hat_k^-1) whitened by the prior's covariance.
L_geo  (Eq. 5): symmetric reprojection error (pixels / sigma_px) of matched keypoints lifted by depth, plus
                dense point-to-plane residuals (metres / depth sigma) from dense.associate.
L_temp (Eq. 7): pull to the previous frame's estimate, whitened by its accumulated information (online.py).
Jacobians are analytic and sparse (each residual touches at most two cameras): the default solver forms the
6N x 6N normal equations from them directly (residuals grouped by camera pair); solver 'scipy' hands the
sparse Jacobian to scipy.optimize.least_squares.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from spark_cli.calib.dense import Associations
from spark_cli.calib.features import PairMatches



def skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrices: skew(a) @ b = a x b."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (M,3) arrays: np.cross's arithmetic (the same bits) without its per-call overhead and copies."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def increment(x6: np.ndarray) -> np.ndarray:
    """[rotvec, t] -> 4x4 (batched): the left increment used by the solver."""
    T = np.tile(np.eye(4), x6.shape[:-1] + (1, 1))
    T[..., :3, :3] = Rotation.from_rotvec(x6[..., :3].reshape(-1, 3)).as_matrix().reshape(x6.shape[:-1] + (3, 3))
    T[..., :3, 3] = x6[..., 3:]
    return T


def _left_jac_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian of SO(3) (batched): d rotvec(R(d) R(phi)) / d d at d = 0."""
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    P = skew(phi)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1 + np.cos(ths)) / (2 * ths * np.sin(ths)))
    return np.eye(3) - 0.5 * P + c * (P @ P)


def log_approx(D: np.ndarray) -> np.ndarray:
    """Inverse of `increment`: [rotvec(R_D), t_D] (batched)."""
    rv = Rotation.from_matrix(D[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(D.shape[:-2] + (3,))
    return np.concatenate([rv, D[..., :3, 3]], axis=-1)


@dataclass
class Matches:
    """Sparse matched keypoints of all pairs, flattened."""

    i: np.ndarray
    j: np.ndarray
    uv_i: np.ndarray
    uv_j: np.ndarray
    p_i: np.ndarray
    p_j: np.ndarray

    @staticmethod
    def from_pairs(pairs: list[PairMatches]) -> "Matches":
        pairs = [p for p in pairs if len(p)]
        if not pairs:
            z2, z3 = np.zeros((0, 2)), np.zeros((0, 3))
            return Matches(np.zeros(0, int), np.zeros(0, int), z2, z2, z3, z3)
        return Matches(
            np.concatenate([np.full(len(p), p.i) for p in pairs]),
            np.concatenate([np.full(len(p), p.j) for p in pairs]),
            np.concatenate([p.uv_i for p in pairs]),
            np.concatenate([p.uv_j for p in pairs]),
            np.concatenate([p.xyz_i for p in pairs]),
            np.concatenate([p.xyz_j for p in pairs]),
        )

    def __len__(self) -> int:
        return len(self.i)


@dataclass
class Problem:
    T0: np.ndarray  # (N,4,4) current estimate, reference frame
    free: list[int]  # cameras with unknowns (not the reference, not failed)
    K: np.ndarray  # (N,3,3)
    matches: Matches | None = None
    dense: Associations | None = None
    prior: np.ndarray | None = None  # (N,4,4) T_hat
    prior_sqrt_info: np.ndarray | None = None  # (N,6,6) L with L^T L = prior information
    temp: np.ndarray | None = None  # (N,4,4) previous frame's estimate
    temp_sqrt_info: np.ndarray | None = None  # (N,6,6)
    lam: float = 1.0  # lambda, Eq. 8
    mu: float = 1.0  # mu, Eq. 8
    sigma_px: float = 1.0  # keypoint reprojection noise, pixels
    robust_k: float = 2.0  # huber threshold in standard deviations
    slot: dict = field(default_factory=dict)
    groups: dict = field(default_factory=dict, repr=False, compare=False)  # _grouping's cache

    def __post_init__(self):
        self.slot = {k: s for s, k in enumerate(self.free)}


def _poses(pb: Problem, x: np.ndarray) -> np.ndarray:
    T = pb.T0.copy()
    if pb.free:
        T[pb.free] = increment(x.reshape(-1, 6)) @ pb.T0[pb.free]
    return T


class _Assembler:
    """Collects residual blocks and their Jacobian blocks (per residual row, 6 columns per camera)."""

    def __init__(self, pb: Problem):
        self.pb, self.r, self.rows, self.cols, self.vals, self.n = pb, [], [], [], [], 0
        self.lut = np.full(len(pb.T0), -1)  # camera -> parameter slot (-1: fixed)
        for k, s in pb.slot.items():
            self.lut[k] = s

    def add(self, r: np.ndarray, cams: list[tuple[np.ndarray, np.ndarray]]):
        """r (M,d); cams: list of (camera index per residual (M,), Jacobian (M,d,6))."""
        M, d = r.shape
        base = self.n + np.arange(M * d).reshape(M, d)
        for cam, J in cams:
            slot = self.lut[np.asarray(cam, dtype=int)] if len(cam) else np.zeros(0, int)
            keep = slot >= 0
            if not keep.any():
                continue
            rr = np.repeat(base[keep][:, :, None], 6, axis=2)
            cc = np.broadcast_to((slot[keep] * 6)[:, None, None] + np.arange(6)[None, None, :], rr.shape)
            self.rows.append(rr.ravel())
            self.cols.append(cc.ravel())
            self.vals.append(J[keep].ravel())
        self.r.append(r.ravel())
        self.n += M * d

    def result(self):
        r = np.concatenate(self.r) if self.r else np.zeros(0)
        ncol = 6 * len(self.pb.free)
        if self.rows:
            J = sp.csr_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))), shape=(self.n, ncol))
        else:
            J = sp.csr_matrix((self.n, ncol))
        return r, J


def _proj_jac(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (M,2) of camera-frame points P (M,3) and d(u,v)/dP (M,2,3)."""
    z = np.maximum(P[:, 2], 1e-6)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    uv = np.stack([fx * P[:, 0] / z + cx, fy * P[:, 1] / z + cy], axis=1)
    J = np.zeros((len(P), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = fx / z, -fx * P[:, 0] / z**2
    J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * P[:, 1] / z**2
    return uv, J


def _reproj_block(T: np.ndarray, K: np.ndarray, a, b, p_a, uv_b, w: float):
    """Residual of point p_a (camera a) reprojected into camera b against keypoint uv_b."""
    Ra, ta, Rb, tb = T[a, :3, :3], T[a, :3, 3], T[b, :3, :3], T[b, :3, 3]
    X = np.einsum("mij,mj->mi", Ra, p_a) + ta
    RbT = np.swapaxes(Rb, 1, 2)
    P = np.einsum("mij,mj->mi", RbT, X - tb)
    uv, Jp = _proj_jac(P, K[b])
    B = np.concatenate([-skew(X), np.broadcast_to(np.eye(3), X.shape + (3,))], axis=2)  # dX/d(xi_a)
    Ja = w * (Jp @ RbT @ B)
    return w * (uv - uv_b), [(a, Ja), (b, -Ja)]


def _p2plane(X: np.ndarray, Q: np.ndarray, nw: np.ndarray, w: np.ndarray):
    """Point-to-plane rows of points X (source), Q (target) and target normals nw, all in the reference frame, with
    whitening w (M,1): residuals (M,) and the Jacobians (M,1,6) of the source and the target camera."""
    XQ = X - Q
    r = w[:, 0] * (nw * XQ).sum(1)
    Ji = w[:, :, None] * np.concatenate([cross(X, nw), nw], axis=1)[:, None, :]
    Jj = w[:, :, None] * np.concatenate([cross(nw, XQ) - cross(Q, nw), -nw], axis=1)[:, None, :]
    return r, Ji, Jj


def _dense_block(pb: Problem, T: np.ndarray, sl: float):
    """The dense associations' residual block, rows in their order (residuals(); _normal_eqs uses _dense_sorted)."""
    d = pb.dense
    # take from contiguous copies: the same values as T[d.i, :3, :3], several times faster (and j's once)
    R, t = np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3])
    Rj = np.take(R, d.j, axis=0)
    X = np.einsum("mij,mj->mi", np.take(R, d.i, axis=0), d.p) + np.take(t, d.i, axis=0)
    Q = np.einsum("mij,mj->mi", Rj, d.q) + np.take(t, d.j, axis=0)
    nw = np.einsum("mij,mj->mi", Rj, d.n)
    r, Ji, Jj = _p2plane(X, Q, nw, (sl / d.sigma)[:, None])
    return r[:, None], [(d.i, Ji), (d.j, Jj)], True


def _turn(C: np.ndarray, t: np.ndarray | None, p: np.ndarray) -> list[np.ndarray]:
    """Rows R p (+ t) of points p (3,M) by per-row rotations C (9,M) and translations t (3,M), coordinates first:
    the bits of np.einsum("mij,mj->mi", R, p) (+ t), whose sum over j of 3 runs as (j0 + j2) + j1."""
    out = []
    for c in range(3):
        v = C[3 * c] * p[0]
        v += C[3 * c + 2] * p[2]
        v += C[3 * c + 1] * p[1]
        if t is not None:
            v += t[c]
        out.append(v)
    return out


def _dense_sorted(pb: Problem, T: np.ndarray, sl: float):
    """_dense_block for _normal_eqs, bit for bit (the same arithmetic per row, test_calib_solver), but formed in the
    order of the normal equations' camera-pair groups (_grouping) and coordinates first: no (M,3,3) rotations
    gathered per row, no (M,1,6) broadcasts, no reordering of the (M,12) Jacobian. Returns the block with its
    residuals in the associations' order (the cost sums them in that order) and, as a 4th element, (the block's
    (M,12) Jacobian in group order, that order (None: as they are), the residuals in it, slots, group cuts)."""
    d = pb.dense
    slots, rows, cuts = _grouping(pb, [d.i, d.j], 1)
    if "dense" not in pb.groups:
        take = (lambda a: np.asarray(a)) if rows is None else (lambda a: np.take(a, rows, axis=0))
        i, j = take(np.asarray(d.i, np.int64)), take(np.asarray(d.j, np.int64))
        runs = np.r_[0, np.flatnonzero((np.diff(i) != 0) | (np.diff(j) != 0)) + 1, len(i)]
        planar = lambda a: np.ascontiguousarray(take(a).T)
        pb.groups["dense"] = (i[runs[:-1]], j[runs[:-1]], np.diff(runs), planar(d.p), planar(d.q), planar(d.n), take(d.sigma))
    ri, rj, cnt, p, q, n, sigma = pb.groups["dense"]
    per_row = lambda a: np.repeat(a.reshape(len(a), -1).T, cnt, axis=1)  # (per run ...) -> (k, M), run by run
    Ci, Cj = per_row(T[ri, :3, :3]), per_row(T[rj, :3, :3])
    X, Q, nw = _turn(Ci, per_row(T[ri, :3, 3]), p), _turn(Cj, per_row(T[rj, :3, 3]), q), _turn(Cj, None, n)
    w = sl / sigma
    e = [X[c] - Q[c] for c in range(3)]
    r = w * ((nw[0] * e[0] + nw[1] * e[1]) + nw[2] * e[2])  # (nw * XQ).sum(1)
    cr = lambda a, b, c: a[(c + 1) % 3] * b[(c + 2) % 3] - a[(c + 2) % 3] * b[(c + 1) % 3]  # cross()'s arithmetic
    if "dense_A" not in pb.groups:  # one buffer per problem (each evaluation's is used up before the next)
        pb.groups["dense_A"] = np.empty((len(r), 12))
    A = pb.groups["dense_A"]
    for c in range(3):
        A[:, c] = w * cr(X, nw, c)
        A[:, 3 + c] = w * nw[c]
        A[:, 6 + c] = w * (cr(nw, e, c) - cr(Q, nw, c))
        A[:, 9 + c] = w * -nw[c]
    r_orig = r
    if rows is not None:
        r_orig = np.empty_like(r)
        r_orig[rows] = r
    return r_orig[:, None], [(d.i, None), (d.j, None)], True, (A, rows, r, slots, cuts)


def _blocks(pb: Problem, T: np.ndarray, grouped: bool = False):
    """Residual blocks at poses T: (r (M,d), [(camera per residual (M,), Jacobian (M,d,6)), ...], geometric?).
    grouped: the dense block as _dense_sorted gives it (for _normal_eqs)."""
    out = []
    sl = np.sqrt(pb.lam)
    m = pb.matches
    if m is not None and len(m) and pb.lam > 0:
        w = sl / pb.sigma_px
        out.append(_reproj_block(T, pb.K, m.i, m.j, m.p_i, m.uv_j, w) + (True,))
        out.append(_reproj_block(T, pb.K, m.j, m.i, m.p_j, m.uv_i, w) + (True,))
    if pb.dense is not None and len(pb.dense) and pb.lam > 0:
        out.append((_dense_sorted if grouped else _dense_block)(pb, T, sl))
    free = np.array(pb.free, dtype=int)
    for target, L, scale in ((pb.prior, pb.prior_sqrt_info, 1.0), (pb.temp, pb.temp_sqrt_info, np.sqrt(pb.mu))):
        if target is None or L is None or scale == 0 or not len(free):
            continue
        D = T[free] @ np.linalg.inv(target[free])
        e = log_approx(D)
        Lk = scale * L[free]
        M = np.tile(np.eye(6), (len(free), 1, 1))
        M[:, :3, :3] = _left_jac_inv(e[:, :3])
        M[:, 3:, :3] = -skew(D[:, :3, 3])  # translation of D turns with the rotation increment
        out.append((np.einsum("kij,kj->ki", Lk, e), [(free, Lk @ M)], False))
    return out


def residuals(pb: Problem, x: np.ndarray, with_jac: bool = True):
    """Stacked residual vector and its sparse Jacobian (scipy's least_squares and the tests use this form)."""
    A = _Assembler(pb)
    for r, cams, _ in _blocks(pb, _poses(pb, x)):
        A.add(r, cams)
    return A.result()


def _grouping(pb: Problem, cams: list[np.ndarray], d: int):
    """(slots (M, cams in block) in group order, the row order that groups a block's residual rows (None: already
    grouped), the groups' row cuts) of a block touching cameras `cams` (each (M,)): the same at every evaluation of
    a problem, so cached on it (keyed by the cameras themselves)."""
    key = (d,) + tuple(np.asarray(c, dtype=int).tobytes() for c in cams)
    if key not in pb.groups:
        ns = len(pb.free)
        lut = np.full(len(pb.T0), -1)
        for k, sl in pb.slot.items():
            lut[k] = sl
        slots = np.stack([lut[np.asarray(c, dtype=int)] for c in cams], 1)  # (M, cams in block)
        M = len(slots)
        gk = np.zeros(M, dtype=np.int64)
        for c in range(slots.shape[1]):
            gk = gk * (ns + 1) + (slots[:, c] + 1)
        rows = None
        if np.any(np.diff(gk) < 0):
            order = np.argsort(gk, kind="stable")
            gk, slots = gk[order], slots[order]
            rows = (order[:, None] * d + np.arange(d)).ravel()
        pb.groups[key] = (slots, rows, np.r_[0, np.flatnonzero(np.diff(gk)) + 1, M] * d)
    return pb.groups[key]


def _normal_eqs(pb: Problem, x: np.ndarray):
    """Huber cost, gradient J^T W r and normal matrix J^T W J (W: IRLS weights) at x, straight from the blocks.

    Also the part of the normal matrix from the geometric terms alone (the information L_temp accumulates).
    Residuals are grouped by the cameras they touch (dense associations come in pair order, and _dense_sorted
    forms them in group order), and each group is one small dense product: no sparse Jacobian is built.
    """
    blocks = _blocks(pb, _poses(pb, x), grouped=True)
    r_all = np.concatenate([b[0].ravel() for b in blocks]) if blocks else np.zeros(0)
    cost, w_all = _huber(r_all, pb.robust_k)
    ns = len(pb.free)
    H, H_geo, g = np.zeros((6 * ns, 6 * ns)), np.zeros((6 * ns, 6 * ns)), np.zeros(6 * ns)
    at = 0
    for r, cams, geo, *pre in blocks:
        M, d = r.shape
        w = w_all[at : at + M * d]
        at += M * d
        if pre:  # rows already in group order
            A, rows, rr, slots, cuts = pre[0]
            if rows is not None:
                w = w[rows]
        else:
            slots, rows, cuts = _grouping(pb, [c for c, _ in cams], d)
            A = np.concatenate([J.reshape(M * d, 6) for _, J in cams], axis=1)  # (M*d, 6 * cams in block)
            if rows is not None:
                A, w, rr = np.take(A, rows, axis=0), w[rows], r.ravel()[rows]
            else:
                rr = r.ravel()
        AW = A * w[:, None]
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            Hg, gg = AW[lo:hi].T @ A[lo:hi], AW[lo:hi].T @ rr[lo:hi]
            sl = slots[lo // d]
            for a, sa in enumerate(sl):
                if sa < 0:
                    continue
                g[6 * sa : 6 * sa + 6] += gg[6 * a : 6 * a + 6]
                for b, sb in enumerate(sl):
                    if sb < 0:
                        continue
                    blk = Hg[6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
                    H[6 * sa : 6 * sa + 6, 6 * sb : 6 * sb + 6] += blk
                    if geo:
                        H_geo[6 * sa : 6 * sa + 6, 6 * sb : 6 * sb + 6] += blk
    return cost, g, H, H_geo, len(r_all)


@dataclass
class Solution:
    T: np.ndarray  # (N,4,4)
    cost: float
    cov: np.ndarray  # (N,6,6) marginal covariance of each free camera's increment (zeros elsewhere)
    nfev: int
    residual_count: int
    info: np.ndarray  # (N,6,6) information of the geometric terms (lambda as in the problem) at the solution


def _huber(r: np.ndarray, k: float) -> tuple[float, np.ndarray]:
    """Huber cost 0.5 * sum rho(r^2) (scipy's convention) and IRLS weights rho'(r^2)."""
    a = np.abs(r)
    small = a <= k
    cost = 0.5 * float(np.sum(np.where(small, r**2, 2 * k * a - k**2)))
    return cost, np.where(small, 1.0, k / np.maximum(a, 1e-300))


def _solve_lm(pb: Problem, n: int, max_iter: int):
    """Levenberg-Marquardt on the same robust cost as least_squares(loss='huber'), via the 6N x 6N normal equations.

    Each iteration costs one evaluation of the normal equations (_normal_eqs) and a tiny dense solve, so
    thousands of residuals and 8+ cameras stay in the millisecond range (least_squares' trust-region SVD of the
    full Jacobian does not). Returns x, cost, evaluations, and the normal matrices at x.
    """
    x = np.zeros(n)
    cost, g, H, H_geo, m = _normal_eqs(pb, x)
    lam, nfev = 1e-4, 1
    for _ in range(max_iter):
        improved = False
        while lam < 1e8:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            c2, g2, H2, Hg2, m = _normal_eqs(pb, x + step)
            nfev += 1
            if c2 <= cost:
                x, g, H, H_geo = x + step, g2, H2, Hg2
                done = cost - c2 < 1e-10 * max(cost, 1e-12) or np.abs(step).max() < 1e-10
                cost, lam, improved = c2, max(lam / 10, 1e-9), True
                break
            lam *= 10
        if not improved or done:
            break
    return x, cost, nfev, H, H_geo, m


def _blocks_of(H: np.ndarray, pb: Problem) -> np.ndarray:
    out = np.zeros((len(pb.T0), 6, 6))
    for s, k in enumerate(pb.free):
        out[k] = H[6 * s : 6 * s + 6, 6 * s : 6 * s + 6]
    return out


def _pinv(A: np.ndarray) -> np.ndarray:
    """np.linalg.pinv of a square matrix, as its inverse where that is the same: 1-norm condition number below 1e12
    (so the 2-norm one is below n 1e12 << 1e15, pinv's cut-off: no singular value is dropped). The SVD's matrix
    products run on all BLAS threads, which on the shared 2-core machine made a 42 x 42 pinv cost ~50 ms of CPU
    where the LU inverse costs 0.05 ms."""
    try:
        inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)
    if np.all(np.isfinite(inv)) and np.abs(A).sum(0).max() * np.abs(inv).sum(0).max() < 1e12:
        return inv
    return np.linalg.pinv(A)


def solve(pb: Problem, max_nfev: int = 30, method: str = "lm", cov: bool = True) -> Solution:
    """Refine from the current estimate; method 'lm' (own normal-equation LM) or 'scipy' (least_squares, trf).

    Both minimize the same cost: 0.5 sum huber(r_k) with unitless residuals r_k (see module doc).
    cov=False skips the covariance (zeros; the online step only needs the information `info`).
    """
    n = 6 * len(pb.free)
    if n == 0:
        return Solution(pb.T0.copy(), 0.0, np.zeros((len(pb.T0), 6, 6)), 0, 0, np.zeros((len(pb.T0), 6, 6)))
    if method == "lm":
        x, cost, nfev, H, H_geo, m = _solve_lm(pb, n, max_nfev)
    elif method == "scipy":
        cache = {}

        def both(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = residuals(pb, x)
            return cache[key]

        res = least_squares(lambda x: both(x)[0], np.zeros(n), jac=lambda x: both(x)[1].toarray(), method="trf", loss="huber",
                            f_scale=pb.robust_k, tr_solver="exact", x_scale="jac", max_nfev=max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10)
        x, cost, nfev = res.x, float(res.cost), int(res.nfev)
        _, _, H, H_geo, m = _normal_eqs(pb, x)
    else:
        raise ValueError(f"unknown solver {method!r} (lm | scipy)")
    # Covariance from the robustly weighted normal matrix at the solution (unitless residuals: sigma = 1).
    cov_all = _pinv(H + 1e-12 * np.eye(n)) if cov else np.zeros((n, n))
    return Solution(_poses(pb, x), cost, _blocks_of(cov_all, pb), nfev, m, _blocks_of(H_geo, pb))


def information(pb: Problem, x: np.ndarray | None = None) -> np.ndarray:
    """Per-camera 6x6 information blocks of the geometric terms only (for degeneracy checks and L_temp)."""
    q = Problem(pb.T0, pb.free, pb.K, pb.matches, pb.dense, lam=pb.lam if pb.lam > 0 else 1.0, sigma_px=pb.sigma_px, robust_k=pb.robust_k)
    H = _normal_eqs(q, np.zeros(6 * len(pb.free)) if x is None else x)[2]
    return _blocks_of(H, pb)


def sqrt_info(cov: np.ndarray, floor_rot: float, floor_t: float) -> np.ndarray:
    """L (6,6) with L^T L = (cov + floor)^-1; floors (rad, m) keep a prior from being over-trusted."""
    C = np.asarray(cov, np.float64) + np.diag([floor_rot**2] * 3 + [floor_t**2] * 3)
    return np.linalg.cholesky(np.linalg.inv(C)).T
