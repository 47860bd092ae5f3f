"""Verification of a camera's pose against the depth of already-placed cameras, independent of the prior.

Every placement decision of `spark calibrate` (from nothing, from rig.yaml / a prior file, online
re-initialization) goes through `score`: a candidate pose of camera k is moved into each placed camera j
and k's points (every pixel of a ~160 px wide grid, not only a registration's inliers) are classified where
they land on j's valid, static depth d_j:
  agree   |z - d_j| <= tol                 (tol = max(verify_sigmas * sigma, verify_tol), sigma from
                                            the sensor model sigma(z) = s0 + s2 (z - 0.4)^2 of both ends)
  front   z < d_j - tol                    k's point lies in space j saw as empty: impossible at the right pose
  behind  z > d_j + tol                    occluded from j: says nothing
and the same from j into k (both directions). Normal agreement is the share of agreeing points whose
normals agree (cos > 0.8). Moving foreground (depth change over the given frames) and depth edges (mixed
pixels) are left out at both ends. Score = agree share - front_weight * front share of the landed points.
A wrong pose puts points into free space (front) or on nothing; a symmetric alternative (a bare room turned
180 deg) agrees as well as the truth: that is what the margin rule of `choose` reports as ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from spark_cli.calib.dense import depth_sigma
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3


@dataclass
class Views:
    """Per camera, on a strided grid: points (N,H,W,3) in the camera frame, normals, usable mask (valid, static,
    no depth edge), intrinsics of the grid."""

    pts: torch.Tensor
    nrm: torch.Tensor
    ok: torch.Tensor
    K: torch.Tensor  # (N,3,3)
    depth: torch.Tensor  # (N,H,W)


@dataclass
class Score:
    score: float  # agree - front_weight * front (landed-point shares, pooled over partners and directions)
    agree: float  # share of landed points on j's surface within tolerance
    front: float  # share in front of j's measured surface (free-space violation)
    normals: float  # share of agreeing points whose normals agree
    landed: int  # points (both directions) landing on usable depth of a partner
    partners: int  # partners with enough landed points
    passed: bool
    reason: str = ""

    def short(self) -> str:
        return f"score {self.score:.2f} (agree {self.agree:.2f}, free-space violations {self.front:.3f}, normals {self.normals:.2f}, {self.landed} pts)"


def prepare(depths: list[list[np.ndarray]], K: np.ndarray, width: int = 160, edge: float = 0.05, moving: float = 0.05) -> Views:
    """Views from the depth maps of one or more frames (depths[f][k]); the first frame's depth is scored.
    A pixel whose depth changes by more than `moving` x z between the frames (moving people) is not used."""
    D = torch.as_tensor(np.stack([np.stack(fr) for fr in depths]), dtype=torch.float32)  # (F,N,H,W)
    s = max(1, D.shape[-1] // width)
    D = D[..., ::s, ::s]
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32).clone()
    Kt[:, :2] /= s  # pixel m of the strided grid is pixel s*m of the original (centres shift by < 1 px: negligible)
    d = D[0]
    valid = (D > 0).all(0)
    static = (D.amax(0) - D.amin(0)) <= moving * d
    # Depth edges / mixed pixels: any 4-neighbour jump > edge * z.
    jump = torch.zeros_like(d)
    jx, jy = (d[:, :, 1:] - d[:, :, :-1]).abs(), (d[:, 1:] - d[:, :-1]).abs()
    jump[:, :, 1:] = torch.maximum(jump[:, :, 1:], jx)
    jump[:, :, :-1] = torch.maximum(jump[:, :, :-1], jx)
    jump[:, 1:] = torch.maximum(jump[:, 1:], jy)
    jump[:, :-1] = torch.maximum(jump[:, :-1], jy)
    N, H, W = d.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    x = (u - Kt[:, 0, 2, None, None]) / Kt[:, 0, 0, None, None] * d
    y = (v - Kt[:, 1, 2, None, None]) / Kt[:, 1, 1, None, None] * d
    P = torch.stack([x, y, d], -1)
    # Normals from central differences 2 grid pixels to either side (1 pixel: Kinect noise at 3 m, ~1.5 cm, is
    # as large as the grid spacing and the normals are noise).
    n = torch.zeros_like(P)
    c = torch.cross(P[:, 2:-2, 4:] - P[:, 2:-2, :-4], P[:, 4:, 2:-2] - P[:, :-4, 2:-2], dim=-1)
    n[:, 2:-2, 2:-2] = c / c.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    n = torch.where(((n * P).sum(-1) > 0)[..., None], -n, n)
    ok = valid & static & (jump <= edge * d)
    ok[:, :2] = False
    ok[:, -2:] = False
    ok[:, :, :2] = False
    ok[:, :, -2:] = False
    return Views(P, n, ok, Kt, d)


def _pair(V: Views, k: int, j: int, T_jk: torch.Tensor, cfg: CalibConfig):
    """Counts (landed, agree, front, normal-agree) of k's usable points moved into j by T_jk (4x4)."""
    N, H, W = V.ok.shape
    m = V.ok[k]
    p = V.pts[k][m] @ T_jk[:3, :3].T + T_jk[:3, 3]
    nk = V.nrm[k][m] @ T_jk[:3, :3].T
    K = V.K[j]
    z = p[:, 2]
    zc = z.clamp(min=1e-6)
    u = torch.round(K[0, 0] * p[:, 0] / zc + K[0, 2]).long()
    v = torch.round(K[1, 1] * p[:, 1] / zc + K[1, 2]).long()
    inside = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z, nk = u[inside], v[inside], z[inside], nk[inside]
    land = V.ok[j][v, u]
    u, v, z, nk = u[land], v[land], z[land], nk[land]
    dj = V.depth[j][v, u]
    sig = torch.sqrt(depth_sigma(z, cfg.depth_sigma0, cfg.depth_sigma2) ** 2 + depth_sigma(dj, cfg.depth_sigma0, cfg.depth_sigma2) ** 2)
    tol = torch.clamp(cfg.verify_sigmas * sig, min=cfg.verify_tol)
    agree = (z - dj).abs() <= tol
    front = z < dj - tol
    nok = ((nk[agree] * V.nrm[j][v[agree], u[agree]]).sum(-1) > 0.8).sum()
    return int(land.sum()), int(agree.sum()), int(front.sum()), int(nok)


def score(V: Views, T: np.ndarray, k: int, partners: list[int], cfg: CalibConfig) -> Score:
    """Verify camera k at pose T[k] against `partners` at T[j] (T: (N,4,4), any common frame)."""
    land = agree = front = nok = 0
    used = 0
    for j in partners:
        if j == k:
            continue
        Tjk = torch.as_tensor(se3.inverse(T[j]) @ T[k], dtype=torch.float32)
        a = _pair(V, k, j, Tjk, cfg)
        b = _pair(V, j, k, torch.linalg.inv(Tjk), cfg)
        if a[0] + b[0] >= cfg.verify_min_points:
            used += 1
        land, agree, front, nok = land + a[0] + b[0], agree + a[1] + b[1], front + a[2] + b[2], nok + a[3] + b[3]
    if land < cfg.verify_min_points:
        return Score(-1.0, 0.0, 0.0, 0.0, land, used, False,
                     f"too little overlap with the placed cameras to verify it ({land} points land on their depth, need {cfg.verify_min_points})")
    ag, fr = agree / land, front / land
    nm = nok / max(agree, 1)
    s = ag - cfg.verify_front_weight * fr
    if fr > cfg.verify_max_front:
        why = (f"{100 * fr:.1f}% of the overlapping points lie in front of surfaces the other cameras measured "
               f"(free space; allowed {100 * cfg.verify_max_front:.0f}%)")
    elif ag < cfg.verify_min_agree:
        why = f"only {100 * ag:.0f}% of the overlapping points agree with the other cameras' depth (need {100 * cfg.verify_min_agree:.0f}%)"
    elif nm < cfg.verify_min_normals:
        why = f"only {100 * nm:.0f}% of the agreeing points have agreeing normals (need {100 * cfg.verify_min_normals:.0f}%)"
    else:
        why = ""
    return Score(s, ag, fr, nm, land, used, not why, why)


@dataclass
class Candidate:
    T: np.ndarray  # (4,4) pose in the common frame
    source: str  # which prior proposed it
    score: Score | None = None
    T0: np.ndarray | None = None  # the proposed pose before the ICP polish (None: T as proposed)


@dataclass
class Decision:
    T: np.ndarray | None  # accepted pose, or the best guess when rejected (None: no candidate at all)
    accepted: bool
    source: str  # winning candidate's source
    margin: float  # best score - runner-up distinct candidate's score (nan: no runner-up)
    best: Score | None
    reason: str  # why not accepted (empty when accepted)
    candidates: list = field(default_factory=list)
    planar: bool = False  # rejected because the camera sees only large planes (place.Placer._check)

    def summary(self) -> str:
        if self.best is None:
            return self.reason
        m = "" if not np.isfinite(self.margin) else f", margin {self.margin:.2f} over the runner-up"
        return f"{self.source}: {self.best.short()}{m}"


def distinct(A: np.ndarray, B: np.ndarray, cfg: CalibConfig) -> bool:
    rot, tr = se3.pose_error(A, B)
    return bool(rot > cfg.verify_distinct_deg or tr > cfg.verify_distinct_t)


def choose(V: Views, T: np.ndarray, k: int, partners: list[int], cands: list[Candidate], cfg: CalibConfig) -> Decision:
    """Score every candidate pose of camera k; accept the best only if it passes and beats the best *distinct*
    runner-up by verify_margin. Two distinct candidates within the margin: ambiguous (reported, not placed)."""
    if not cands:
        return Decision(None, False, "", float("nan"), None, "no prior proposed a pose for it")
    Tk = T.copy()
    for c in cands:
        Tk[k] = c.T
        c.score = score(V, Tk, k, partners, cfg)
    order = sorted(cands, key=lambda c: -c.score.score)
    best = order[0]
    rival = next((c for c in order[1:] if distinct(c.T, best.T, cfg)), None)
    margin = best.score.score - rival.score.score if rival is not None else float("nan")
    d = Decision(best.T, False, best.source, margin, best.score, "", order)
    if not best.score.passed:
        d.reason = f"no candidate pose passes verification; best ({best.source}): {best.score.reason}"
    elif rival is not None and rival.score.passed and margin < cfg.verify_margin:
        deg, dist = se3.pose_error(best.T, rival.T)
        d.reason = (f"ambiguous: two registrations {deg:.0f} deg / {dist:.2f} m apart explain the depth equally well "
                    f"(scores {best.score.score:.2f} {best.source} vs {rival.score.score:.2f} {rival.source}, margin {margin:.2f} "
                    f"< {cfg.verify_margin:g}); give a rough pose in rig.yaml")
    else:
        d.accepted = True
    return d
