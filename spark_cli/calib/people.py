"""Moving people as correspondences that need no texture: pose proposals from their 3-D tracks.

Plain walls line up under slides along them and under the room's turns, so a depth-only registration cannot
tell the truth from its look-alikes; a person walking through a synchronized rig is seen by two cameras at the
same place in the same frame. Per camera and frame the foreground (verify.Views.dyn: nearer than the pixel's
farthest reading over the frames) is split into blobs (connected components on the ~160 px grid); each blob
gives its 3-D centroid and a point 0.5 m up its principal axis (a person is tall and narrow: the axis is the
vertical, oriented towards the image's top), two points that a single straight walk does not leave collinear.

`propose` (camera k against a placed partner p):
  1. every same-frame blob pair (f, a in k, b in p) is a putative correspondence (1-2 people: all assignments);
  2. RANSAC over pairs of them from different frames (each hypothesis: Kabsch on 4 points, batched in torch),
     counted by the correspondences whose centroids land within `people_gate` (a person seen from two sides:
     the centroids differ by 10-20 cm), refitted on the consensus;
  3. each coarse hypothesis is refined by `track_icp`: point-to-plane on the static depth of the placed cameras
     (people-free background clouds) plus a free-space term of the people *within the same frame only*: a moving
     point landing in space the other camera saw empty is pulled, in that camera's image plane, to its nearest
     foreground pixel (both ways). Matching the people's surfaces in 3-D instead pulled the pose by a person's
     thickness (seen front and back: 18 cm measured).
The same ICP is the pin test of calib/place.py (refined from 30 cm around a winner, does it end where it was?).
The candidates go to the same verification and margin rule as every other proposal (calib/place.py).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from spark_cli.calib.priors import kabsch
from spark_cli.calib.solver import cross
from spark_cli.calib.verify import Views, distinct
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3

_UP = 0.5  # metres along a blob's principal axis: its second track point


def blobs(V: Views, k: int, min_px: int) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Per frame: (centroid, point _UP up the principal axis) of each foreground blob of camera k that does not
    touch the grid's border (a person cut by the image edge has a shifted centroid)."""
    F, N, H, W = V.dyn.shape
    out = []
    for f in range(F):
        m = V.dyn[f, k].numpy()
        lab, n = ndimage.label(m)
        fr = []
        if n:
            pts = V.all_pts[f, k].numpy()
            sl = ndimage.find_objects(lab)
            for i, s in enumerate(sl):
                if s[0].start <= 3 or s[1].start <= 3 or s[0].stop >= H - 3 or s[1].stop >= W - 3:
                    continue
                p = pts[lab == i + 1]
                if len(p) < min_px:
                    continue
                c = p.mean(0)
                _, _, Vt = np.linalg.svd(p - c, full_matrices=False)
                a = Vt[0] if Vt[0][1] < 0 else -Vt[0]  # towards the image's top (camera -y)
                fr.append((c, c + _UP * a))
        out.append(fr)
    return out


def track_hypotheses(bk: list, bp: list, cfg: CalibConfig) -> list[np.ndarray]:
    """Coarse T_pk from same-frame blob correspondences (RANSAC over pairs of them in different frames), best
    supported first, distinct (> verify_distinct_deg / _t apart)."""
    corr = [(f, a, b) for f in range(len(bk)) for a in bk[f] for b in bp[f]]
    if len(corr) < 2:
        return []
    fr = np.array([c[0] for c in corr])
    A = torch.as_tensor(np.array([[c[1][0], c[1][1]] for c in corr]), dtype=torch.float64)  # (C,2,3) in k
    B = torch.as_tensor(np.array([[c[2][0], c[2][1]] for c in corr]), dtype=torch.float64)  # (C,2,3) in p
    i, j = np.triu_indices(len(corr), 1)
    keep = fr[i] != fr[j]
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return []
    # At most a few thousand hypotheses: every pair for 1-2 people over <= 10 frames.
    if len(i) > 4000:
        sel = np.random.default_rng(cfg.seed).choice(len(i), 4000, replace=False)
        i, j = i[sel], j[sel]
    p = torch.cat([A[i], A[j]], 1)  # (H,4,3)
    q = torch.cat([B[i], B[j]], 1)
    far = (p[:, 0] - p[:, 2]).norm(dim=-1) > cfg.people_min_spread  # the two frames' centroids apart
    p, q = p[far], q[far]
    if len(p) == 0:
        return []
    R, t = kabsch(p, q)
    ca = A[:, 0]  # (C,3)
    res = (ca[None] @ R.transpose(1, 2) + t[:, None] - B[None, :, 0]).norm(dim=-1)  # (H,C)
    inl = res < cfg.people_gate
    # Support: frames with at least one consistent correspondence, then the count (one person per frame is
    # as good as two: frames, not pairs, are the independent evidence).
    fr_t = torch.as_tensor(fr)
    nframes = torch.zeros(len(R), dtype=torch.long)
    for f in np.unique(fr):
        nframes += inl[:, fr_t == int(f)].any(1).long()
    rank = nframes * 1000 + inl.sum(1)
    order = torch.argsort(rank, descending=True).tolist()
    out: list[np.ndarray] = []
    for h in order[:200]:
        if nframes[h] < cfg.people_min_frames:
            break
        m = inl[h]
        R2, t2 = kabsch(A[m].reshape(1, -1, 3), B[m].reshape(1, -1, 3))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R2[0].numpy(), t2[0].numpy()
        if all(distinct(T, o, cfg) for o in out):
            out.append(T)
        if len(out) >= cfg.people_hypotheses:
            break
    return out


def _fg(V: Views, k: int) -> np.ndarray:
    """Camera k's foreground points of every frame, (M,4): x, y, z and the frame index."""
    F = V.dyn.shape[0]
    parts = []
    for f in range(F):
        p = V.all_pts[f, k][V.dyn[f, k]].numpy().astype(np.float64)
        parts.append(np.c_[p, np.full(len(p), f, np.float64)])
    return np.concatenate(parts) if parts else np.zeros((0, 4))


def _shifted(x: np.ndarray, t: np.ndarray, sign: float = 1.0) -> np.ndarray:
    """x + t (sign 1) or x - t (sign -1) for points x (M,3) and a vector t: column by column (the same bits; numpy's
    broadcast over rows of 3 is ~3x slower), into a new C-ordered array (the layout the matmuls after it see)."""
    out = np.empty(x.shape)
    op = np.add if sign > 0 else np.subtract
    for c in range(3):
        op(x[:, c], t[c], out=out[:, c])
    return out


def _rows(blocks: list) -> tuple[np.ndarray, np.ndarray]:
    """Stacked Jacobian rows sign * (p x a, a) (M,6) and residuals (M,) of the row blocks (points (m,3), axis (m,3) or
    (3,), residuals (m,), sign +-1): block by block into one array (the same bits as stacking the points and axes
    first, without the copies)."""
    m = sum(len(b[2]) for b in blocks)
    J, r = np.empty((m, 6)), np.empty(m)
    o = 0
    for p, a, rr, sign in blocks:
        e = o + len(rr)
        ax = a if a.ndim == 2 else a[None]
        c = J[o:e]
        c[:, 0] = p[:, 1] * ax[:, 2] - p[:, 2] * ax[:, 1]  # solver.cross's arithmetic
        c[:, 1] = p[:, 2] * ax[:, 0] - p[:, 0] * ax[:, 2]
        c[:, 2] = p[:, 0] * ax[:, 1] - p[:, 1] * ax[:, 0]
        c[:, 3:] = ax
        if sign < 0:
            np.negative(c, out=c)
        r[o:e] = rr
        o = e
    return J, r


class Tracks:
    """What proposals for camera k share: blobs and foreground points per camera (built on demand)."""

    def __init__(self, V: Views, cfg: CalibConfig, cloud):
        self.V, self.cfg, self.cloud = V, cfg, cloud  # cloud(k): priors.Cloud of camera k (points, smooth normals)
        self._blobs: dict[int, list] = {}
        self._fg: dict[int, np.ndarray] = {}
        self._dt: dict = {}
        self._tgt: dict = {}
        self._icp: dict = {}  # track_icp results by (camera, start, partners, their poses, use_people)
        self._ord: dict[int, np.ndarray] = {}
        self._depth, self._dyn = np.ascontiguousarray(V.depths.numpy()), np.ascontiguousarray(V.dyn.numpy())  # flat gathers in _pull
        self._K = V.K.numpy().astype(np.float64)

    def blobs(self, k: int) -> list:
        if k not in self._blobs:
            self._blobs[k] = blobs(self.V, k, self.cfg.people_min_px)
        return self._blobs[k]

    def fg(self, k: int) -> np.ndarray:
        if k not in self._fg:
            self._fg[k] = _fg(self.V, k)
        return self._fg[k]

    def moving(self, k: int) -> int:
        """Frames in which camera k sees at least one blob."""
        return sum(1 for fr in self.blobs(k) if fr)

    def propose(self, k: int, T: np.ndarray, partners: list[int], p: int) -> list[np.ndarray]:
        """Candidate poses of camera k (common frame of T) from the tracks it shares with partner p, refined by
        track_icp against all placed `partners`."""
        hyps = track_hypotheses(self.blobs(k), self.blobs(p), self.cfg)
        return [self.track_icp(k, T[p] @ H, T, partners) for H in hyps]

    def _nearest(self, j: int) -> np.ndarray:
        """(F,2,H,W): row and column of camera j's nearest foreground pixel in each frame (-1: none that frame).
        int16 where the image allows (a quarter of int64's memory: _pull's random gathers miss the cache less)."""
        if j not in self._dt:
            F, _, H, W = self.V.dyn.shape
            out = np.full((F, 2, H, W), -1, np.int16 if max(H, W) < 2**15 else np.int64)
            for f in range(F):
                m = self._dyn[f, j]
                if m.any():
                    out[f] = ndimage.distance_transform_edt(~m, return_indices=True)[1]
            self._dt[j] = out
        return self._dt[j]

    def _pull(self, x: np.ndarray, fr: np.ndarray, Tj: np.ndarray, j: int, gate: float):
        """Moving points x (M,3, common frame) of frames fr (M,) seen in camera j at pose Tj: those in space j saw
        empty (nearer than j's depth by > 10 cm, off j's foreground) with their offset in j's image plane to j's
        nearest foreground pixel of the same frame, metric at their depth. Returns (index, rx, ry)."""
        near = self._nearest(j)
        _, N, H, W = self._dyn.shape
        pj = _shifted(x, Tj[:3, 3], -1.0) @ Tj[:3, :3]
        Kj = self._K[j]
        z = pj[:, 2]
        zc = np.maximum(z, 1e-6)
        uf, vf = Kj[0, 0] * pj[:, 0] / zc + Kj[0, 2], Kj[1, 1] * pj[:, 1] / zc + Kj[1, 2]
        u, v = np.round(uf).astype(np.int64), np.round(vf).astype(np.int64)
        # 0 <= u < W as one unsigned compare (a negative u wraps above W)
        ii = np.flatnonzero((z > 0.1) & (u.view(np.uint64) < W) & (v.view(np.uint64) < H))
        pix = v[ii] * W + u[ii]  # flat indices: one gather per array instead of four-index fancy indexing
        at = (fr[ii] * N + j) * (H * W) + pix
        dj = self._depth.reshape(-1)[at]
        nat = fr[ii] * (2 * H * W) + pix  # near: (F,2,H,W), row plane first
        nr = near.reshape(-1)[nat]
        # Only points in seen-empty space pull: j's silhouette misses parts of a person (mixed pixels, feet at the
        # floor's depth), and a point behind j's surface may be hidden there -- neither says anything.
        zi = z[ii]
        free = np.flatnonzero((dj > 0) & (zi < dj - 0.1) & ~self._dyn.reshape(-1)[at] & (nr >= 0))
        ii, nat, nr, zi = ii[free], nat[free], nr[free], zi[free]
        rx = (uf[ii] - near.reshape(-1)[nat + H * W]) * zi / Kj[0, 0]
        ry = (vf[ii] - nr) * zi / Kj[1, 1]
        keep = np.flatnonzero(np.hypot(rx, ry) < gate)
        return ii[keep], rx[keep], ry[keep]

    def _order(self, k: int) -> np.ndarray:
        """Camera k's cloud points in the order of a k-d tree over them: neighbours in space next to each other, so
        that queries in that order walk the partners' tree mostly where the previous one did (~20 % faster queries;
        the answers, per point, are the same in any order)."""
        if k not in self._ord:
            self._ord[k] = cKDTree(self.cloud(k).pts).indices
        return self._ord[k]

    def _targets(self, T: np.ndarray, partners: list[int]):
        """The partners' static clouds and normals in the common frame, their k-d tree, and their moving points with
        frame indices: the same for every ICP against the same placed partners (their poses do not change while
        a placement runs), so built once."""
        key = (tuple(partners), np.stack([T[j] for j in partners]).tobytes())
        if key not in self._tgt:
            Q, Nq, theirs = [], [], {}
            for j in partners:
                c = self.cloud(j)
                R, t = T[j][:3, :3], T[j][:3, 3]
                Q.append(c.pts @ R.T + t)
                Nq.append(np.asarray(c.pc.normals) @ R.T)
                g = self.fg(j)
                theirs[j] = (g[:, :3] @ R.T + t, g[:, 3].astype(np.int64))
            Q, Nq = np.concatenate(Q), np.concatenate(Nq)
            self._tgt = {key: (Q, Nq, cKDTree(Q) if len(Q) >= 50 else None, theirs)}  # one entry: the latest partners
        return self._tgt[key]

    def opposed(self, k: int, X: np.ndarray, T: np.ndarray, partners: list[int]) -> bool:
        """Whether every person camera k (at X) and a partner see in the same frame (blob centroids within
        people_gate) is seen from opposite sides (rays > people_opposed_deg apart), or none is shared: a person seen front and
        back bounds the distance between the two cameras along their rays from one side only (the person could be
        thicker), so such people do not pin that distance down, whatever an ICP converges to."""
        for f, mine in enumerate(self.blobs(k)):
            for ck, _ in mine:
                wk = X[:3, :3] @ ck + X[:3, 3]
                for j in partners:
                    for cj, _ in self.blobs(j)[f]:
                        wj = T[j][:3, :3] @ cj + T[j][:3, 3]
                        if np.linalg.norm(wk - wj) > self.cfg.people_gate:
                            continue
                        a, b = wk - X[:3, 3], wj - T[j][:3, 3]
                        if a @ b > np.cos(np.radians(self.cfg.people_opposed_deg)) * np.linalg.norm(a) * np.linalg.norm(b):
                            return False
        return True

    def track_icp(self, k: int, T0: np.ndarray, T: np.ndarray, partners: list[int], use_people: bool = True) -> np.ndarray:
        """ICP of camera k from T0 onto the placed `partners` (poses T): point-to-plane on their depth (voxel clouds
        with smooth normals: the verification grid's normals are too noisy at 3 m and bias it) plus a free-space
        term per frame, both ways: a moving point of k landing in space partner j saw empty in the same frame is
        pulled, in j's image plane only, to j's nearest foreground pixel, and j's moving points into k likewise (a
        person seen from two sides has its surfaces 10-20 cm apart in depth, not across the image: matching the
        surfaces in 3-D pulled the pose by that much). The static gate shrinks from people_icp_gate. use_people=False:
        the static term alone (what the walls pin without the people)."""
        # The same ICP is asked for twice (a candidate's people pull, then the pin test's unshifted start from the
        # winner it became): cached on the exact inputs.
        key = (k, np.asarray(T0, np.float64).tobytes(), tuple(partners), np.stack([T[j] for j in partners]).tobytes(), use_people)
        if key not in self._icp:
            self._icp[key] = self._track_icp(k, T0, T, partners, use_people)
        return self._icp[key].copy()

    def _track_icp(self, k: int, T0: np.ndarray, T: np.ndarray, partners: list[int], use_people: bool) -> np.ndarray:
        cfg = self.cfg
        S = self.cloud(k).pts
        Q, Nq, ts, theirs = self._targets(T, partners)
        if len(Q) < 50:
            return T0
        Fk = self.fg(k)
        fk = Fk[:, 3].astype(np.int64)
        X = np.asarray(T0, np.float64).copy()
        w_dyn = (cfg.people_icp_static_sigma / cfg.people_icp_sigma) ** 2
        order = self._order(k)
        d, idx = np.empty(len(S)), np.empty(len(S), np.int64)
        for it in range(cfg.people_icp_iters):
            gate = max(cfg.people_icp_gate * (0.7 ** it), cfg.people_icp_min_static_gate)
            R, t = X[:3, :3], X[:3, 3]
            xs = _shifted(S @ R.T, t)
            d[order], idx[order] = ts.query(xs[order], distance_upper_bound=gate)  # in space order: each point alike
            ok = np.isfinite(d)
            if ok.sum() < 50:
                break
            io = idx[ok]
            xs_, q_, n_ = xs[ok], Q[io], Nq[io]
            # row blocks (points, axis, residual, sign): residual = sign * (axis . point') + const, Jacobian sign * (p x a, a);
            # an axis is per point (the static normals) or one vector for the block (an image axis of the pull)
            blocks = [(xs_, n_, ((xs_ - q_) * n_).sum(1), 1.0)]
            xw = _shifted(Fk[:, :3] @ R.T, t)
            for j in partners if use_people else []:
                # k's points into j (r along j's image axes); j's points into k (the moved frame is k's: sign -1)
                for (pts, fr), Tc, c, sign in (((xw, fk), T[j], j, 1.0), (theirs[j], X, k, -1.0)):
                    if not len(pts):
                        continue
                    idx_, rx, ry = self._pull(pts, fr, Tc, c, cfg.people_icp_min_gate)
                    p = pts[idx_]
                    blocks += [(p, Tc[:3, 0], rx, sign), (p, Tc[:3, 1], ry, sign)]
            J, r = _rows(blocks)
            w = np.full(len(J), w_dyn)
            w[: len(xs_)] = 1.0
            w[len(xs_):] *= np.minimum(1.0, cfg.people_icp_sigma / np.maximum(np.abs(r[len(xs_):]), 1e-9))  # Huber
            Jw = J * w[:, None]
            delta = -np.linalg.solve(Jw.T @ J + 1e-6 * np.eye(6), Jw.T @ r)
            X = se3.from_rotvec_t(delta) @ X
            if np.linalg.norm(delta) < 1e-4:  # 0.006 deg / 0.1 mm a step: a candidate needs no more (the refinement follows)
                break
        return X
