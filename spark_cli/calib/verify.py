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
pixels) are left out at both ends. Score = agree share - front_weight * front share of the landed points
- dyn_weight * the front share of the *moving* points: in every given frame, k's foreground (nearer than that
pixel's farthest reading over the frames: people walking) is moved into j and compared with j's depth of the same
frame (the rig is synchronized): at the right pose a person k sees is where j sees it or hidden from j, at a
wrong one it floats in space j saw empty. In bare,
symmetric rooms (plain walls, a square box) that is the only evidence that tells turned poses apart.
A wrong pose puts points into free space (front) or on nothing; a symmetric alternative (a bare room turned
180 deg) agrees as well as the truth: that is what the margin rule of `choose` reports as ambiguous, unless the
people settle it (`_people_tie`: under one pose they coincide with the partners' people, under the others not).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from spark_cli.calib.dense import depth_sigma
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3


@dataclass
class Views:
    """Per frame and camera, on a strided grid: points (F,N,H,W,3) in the camera frame and depth; for the scored
    (first) frame normals and the usable mask (valid, static, no depth edge); each frame's moving foreground;
    intrinsics of the grid."""

    all_pts: torch.Tensor  # (F,N,H,W,3)
    nrm: torch.Tensor  # (N,H,W,3)
    ok: torch.Tensor  # (N,H,W)
    K: torch.Tensor  # (N,3,3)
    depths: torch.Tensor  # (F,N,H,W)
    dyn: torch.Tensor  # (F,N,H,W) each frame's foreground (nearer than that pixel's farthest reading), no depth edge
    floor: dict = field(default_factory=dict)  # camera -> (n, d) of the floor its people walk on (None: unknown)
    moving: dict = field(default_factory=dict, repr=False)  # camera -> its moving points and their frames (_moving)
    usable: dict = field(default_factory=dict, repr=False)  # camera -> its usable points and normals (_pair)
    counts: dict = field(default_factory=dict, repr=False)  # (_pair / _dyn_pair, k, j, T_jk, tolerances) -> counts (_counts)

    @property
    def pts(self) -> torch.Tensor:  # (N,H,W,3), the scored frame
        return self.all_pts[0]

    @property
    def depth(self) -> torch.Tensor:  # (N,H,W)
        return self.depths[0]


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
    dyn_front: float = 0.0  # share of landed moving points in front of the partner's depth of the same frame
    dyn_landed: int = 0
    dyn_agree: int = 0  # landed moving points on a partner's moving points of the same frame, at its depth
    floor_deg: float = 0.0  # angle between k's floor and a partner's under the pose (0: unknown)

    def short(self) -> str:
        return f"score {self.score:.2f} (agree {self.agree:.2f}, free-space violations {self.front:.3f}, normals {self.normals:.2f}, {self.landed} pts)"


def prepare(depths: list[list[np.ndarray]], K: np.ndarray, width: int = 160, edge: float = 0.05, moving: float = 0.05) -> Views:
    """Views from the depth maps of one or more frames (depths[f][k]); the first frame's depth is scored.
    A pixel whose depth changes by more than `moving` x z between the frames (moving people) is not used."""
    D = torch.as_tensor(np.stack([np.stack(fr) for fr in depths]), dtype=torch.float32)  # (F,N,H,W)
    s = max(1, D.shape[-1] // width)
    D = D[..., ::s, ::s].contiguous()  # flat gathers below index it without a copy
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32).clone()
    Kt[:, :2] /= s  # pixel m of the strided grid is pixel s*m of the original (centres shift by < 1 px: negligible)
    d = D[0]
    valid = (D > 0).all(0)
    far = D.amax(0)
    static = (far - D.amin(0)) <= moving * d
    # Depth edges / mixed pixels: any 4-neighbour jump > edge * z (per frame).
    jump = torch.zeros_like(D)
    jx, jy = (D[..., :, 1:] - D[..., :, :-1]).abs(), (D[..., 1:, :] - D[..., :-1, :]).abs()
    jump[..., :, 1:] = torch.maximum(jump[..., :, 1:], jx)
    jump[..., :, :-1] = torch.maximum(jump[..., :, :-1], jx)
    jump[..., 1:, :] = torch.maximum(jump[..., 1:, :], jy)
    jump[..., :-1, :] = torch.maximum(jump[..., :-1, :], jy)
    smooth = jump <= edge * D
    N, H, W = d.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    x = (u - Kt[:, 0, 2, None, None]) / Kt[:, 0, 0, None, None] * D
    y = (v - Kt[:, 1, 2, None, None]) / Kt[:, 1, 1, None, None] * D
    PF = torch.stack([x, y, D], -1)  # (F,N,H,W,3)
    P = PF[0]
    # Normals from central differences 2 grid pixels to either side (1 pixel: Kinect noise at 3 m, ~1.5 cm, is
    # as large as the grid spacing and the normals are noise).
    n = torch.zeros_like(P)
    c = torch.cross(P[:, 2:-2, 4:] - P[:, 2:-2, :-4], P[:, 4:, 2:-2] - P[:, :-4, 2:-2], dim=-1)
    n[:, 2:-2, 2:-2] = c / c.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    n = torch.where(((n * P).sum(-1) > 0)[..., None], -n, n)
    ok = valid & static & smooth[0]
    border = torch.zeros_like(ok)
    border[:, :2] = border[:, -2:] = border[:, :, :2] = border[:, :, -2:] = True
    ok &= ~border
    # Foreground of each frame: nearer than the farthest reading of that pixel over the frames (the person, not
    # the wall it uncovers elsewhere: a wall agrees under a slide along itself and would dilute the evidence).
    dyn = (D > 0) & (D < far - moving * far) & smooth & ~border[None]
    return Views(PF, n, ok, Kt, D, dyn)


def _pixels(K: torch.Tensor, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, H: int, W: int):
    """The projection of the counts: the flat pixel index (0 where not inside) and the inside mask of points with
    coordinates x, y, z (any shape, e.g. (steps, points) planes) in a camera with intrinsics K. The
    in-image test is on the rounded floats (the same pixels: indices < 2^24 are exact); callers gather once, where
    they need to, instead of four boolean gathers per projection."""
    zc = z.clamp(min=1e-6)
    uf = torch.round(K[0, 0] * x / zc + K[0, 2])
    vf = torch.round(K[1, 1] * y / zc + K[1, 2])
    inside = (z > 0.1) & (uf >= 0) & (uf < W) & (vf >= 0) & (vf < H)
    return torch.where(inside, vf * W + uf, 0.0).long(), inside


def _tolerance(z: torch.Tensor, dj: torch.Tensor, cfg: CalibConfig) -> torch.Tensor:
    sig = torch.sqrt(depth_sigma(z, cfg.depth_sigma0, cfg.depth_sigma2) ** 2 + depth_sigma(dj, cfg.depth_sigma0, cfg.depth_sigma2) ** 2)
    return torch.clamp(cfg.verify_sigmas * sig, min=cfg.verify_tol)


def _moving(V: Views, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera k's moving points of every frame (M,3) and their frame indices (M,), built once per camera."""
    if k not in V.moving:
        m = V.dyn[:, k]
        V.moving[k] = (V.all_pts[:, k][m], m.nonzero()[:, 0])
    return V.moving[k]


def _dyn_pair(V: Views, k: int, j: int, T_jk: torch.Tensor, cfg: CalibConfig) -> tuple[int, int, int]:
    """(landed, front, agree) of k's moving points of every frame moved into j, against j's depth of the same frame;
    agree: on j's own moving points of that frame, within tolerance (the same person at the same place)."""
    F, N, H, W = V.dyn.shape
    pts, fr = _moving(V, k)
    if not len(pts):
        return 0, 0, 0
    q = pts @ T_jk[:3, :3].T + T_jk[:3, 3]
    pix, inside = _pixels(V.K[j], q[:, 0], q[:, 1], q[:, 2], H, W)
    i = inside.nonzero().squeeze(1)
    z, at = q[i, 2], (fr[i] * N + j) * (H * W) + pix[i]  # flat gathers (4-index: ~3x slower)
    dj = V.depths.reshape(-1)[at]
    on = dj > 0
    z, dj, moving = z[on], dj[on], V.dyn.reshape(-1)[at[on]]
    tol = _tolerance(z, dj, cfg)
    return int(on.sum()), int((z < dj - tol).sum()), int((moving & ((z - dj).abs() <= tol)).sum())


def dyn_line(V: Views, k: int, j: int, T_jk: np.ndarray, e: np.ndarray, steps: np.ndarray, cfg: CalibConfig) -> np.ndarray:
    """_dyn_pair along a line of poses, both ways: T_jk moved by s * e (e in j's frame) for every s of `steps`;
    (S,2) landed and in-front counts of k's moving points in j plus j's in k (the same frame's depth)."""
    H, W = V.dyn.shape[-2:]
    out = np.zeros((len(steps), 2), np.int64)
    R = torch.as_tensor(T_jk[:3, :3], dtype=torch.float32)
    t = torch.as_tensor(T_jk[:3, 3], dtype=torch.float32)
    off = torch.as_tensor(np.outer(steps, e), dtype=torch.float32)  # (S,3)
    for a, b, fwd in ((k, j, True), (j, k, False)):
        pts, fr = _moving(V, a)
        if not len(pts):
            continue
        # into b: R p + t + s e (k into j), or R^T (p - t - s e) (j into k); (S,M) per coordinate
        if fwd:
            base = pts @ R.T + t
            x, y, z = (base[:, c][None] + off[:, c, None] for c in range(3))
        else:
            P = ((pts - t)[None] - off[:, None]) @ R
            x, y, z = P[..., 0], P[..., 1], P[..., 2]
        pix, inside = _pixels(V.K[b], x, y, z, H, W)
        dj = V.depths.reshape(-1)[(fr * V.dyn.shape[1] + b) * (H * W) + pix]
        on = inside & (dj > 0)
        out[:, 0] += on.sum(1).numpy()
        i = on.reshape(-1).nonzero().squeeze(1)  # the tolerance only where a point landed
        zo, do = z.reshape(-1)[i], dj.reshape(-1)[i]
        out[:, 1] += torch.bincount(i[zo < do - _tolerance(zo, do, cfg)] // len(pts), minlength=len(steps)).numpy()
    return out


def _pair(V: Views, k: int, j: int, T_jk: torch.Tensor, cfg: CalibConfig):
    """Counts (landed, agree, front, normal-agree) of k's usable points moved into j by T_jk (4x4)."""
    N, H, W = V.ok.shape
    if k not in V.usable:  # scored hundreds of times per placement: masked once
        V.usable[k] = (V.pts[k][V.ok[k]], V.nrm[k][V.ok[k]])
    pk, nk = V.usable[k]
    p = pk @ T_jk[:3, :3].T + T_jk[:3, 3]
    nk = nk @ T_jk[:3, :3].T
    pix, inside = _pixels(V.K[j], p[:, 0], p[:, 1], p[:, 2], H, W)
    i = (inside & V.ok[j].reshape(-1)[pix]).nonzero().squeeze(1)
    pix, z, nk = pix[i], p[i, 2], nk[i]
    dj = V.depth[j].reshape(-1)[pix]
    tol = _tolerance(z, dj, cfg)
    agree = (z - dj).abs() <= tol
    front = z < dj - tol
    nok = ((nk[agree] * V.nrm[j].reshape(-1, 3)[pix[agree]]).sum(-1) > 0.8).sum()
    return len(i), int(agree.sum()), int(front.sum()), int(nok)


def _counts(fn, V: Views, k: int, j: int, T_jk: torch.Tensor, cfg: CalibConfig):
    """fn(V, k, j, T_jk, cfg), cached: a pair at the same relative pose is scored again under other partner sets and
    by other callers (plain-people seed 0: 712 of 1548 pairs were such repeats)."""
    key = (fn.__name__, k, j, T_jk.numpy().tobytes(), cfg.depth_sigma0, cfg.depth_sigma2, cfg.verify_sigmas, cfg.verify_tol)
    if key not in V.counts:
        V.counts[key] = fn(V, k, j, T_jk, cfg)
    return V.counts[key]


def score(V: Views, T: np.ndarray, k: int, partners: list[int], cfg: CalibConfig) -> Score:
    """Verify camera k at pose T[k] against `partners` at T[j] (T: (N,4,4), any common frame)."""
    land = agree = front = nok = dland = dfront = dagree = 0
    used = 0
    for j in partners:
        if j == k:
            continue
        Tjk = torch.as_tensor(se3.inverse(T[j]) @ T[k], dtype=torch.float32)
        Tkj = torch.linalg.inv(Tjk)
        a = _counts(_pair, V, k, j, Tjk, cfg)
        b = _counts(_pair, V, j, k, Tkj, cfg)
        if a[0] + b[0] >= cfg.verify_min_points:
            used += 1
        land, agree, front, nok = land + a[0] + b[0], agree + a[1] + b[1], front + a[2] + b[2], nok + a[3] + b[3]
        for dl, df, da in (_counts(_dyn_pair, V, k, j, Tjk, cfg), _counts(_dyn_pair, V, j, k, Tkj, cfg)):
            dland, dfront, dagree = dland + dl, dfront + df, dagree + da
    if land < cfg.verify_min_points:
        return Score(-1.0, 0.0, 0.0, 0.0, land, used, False,
                     f"too little overlap with the placed cameras to verify it ({land} points land on their depth, need {cfg.verify_min_points})")
    bad_floor, floor_deg = _floor_error(V, T, k, partners, cfg)
    ag, fr = agree / land, front / land
    nm = nok / max(agree, 1)
    dfr = dfront / dland if dland >= cfg.verify_min_dyn_points else 0.0  # too few moving points: no evidence
    s = ag - cfg.verify_front_weight * fr - cfg.verify_dyn_weight * dfr
    if bad_floor:
        why = bad_floor
    elif dfr > cfg.verify_max_dyn_front:
        why = (f"{100 * dfr:.0f}% of the moving points (people) it sees land in space the other cameras saw empty in the same "
               f"frame (allowed {100 * cfg.verify_max_dyn_front:.0f}%)")
    elif fr > cfg.verify_max_front:
        why = (f"{100 * fr:.1f}% of the overlapping points lie in front of surfaces the other cameras measured "
               f"(free space; allowed {100 * cfg.verify_max_front:.0f}%)")
    elif ag < cfg.verify_min_agree:
        why = f"only {100 * ag:.0f}% of the overlapping points agree with the other cameras' depth (need {100 * cfg.verify_min_agree:.0f}%)"
    elif nm < cfg.verify_min_normals:
        why = f"only {100 * nm:.0f}% of the agreeing points have agreeing normals (need {100 * cfg.verify_min_normals:.0f}%)"
    else:
        why = ""
    return Score(s, ag, fr, nm, land, used, not why, why, dfr, dland, dagree, floor_deg)


def contradictions(V: Views, T: np.ndarray, cams: list[int], cfg: CalibConfig) -> list[tuple[int, int, float, int]]:
    """Pairs of cameras whose depth contradicts each other at poses T: (k, j, free-space share, landed points) where
    at least verify_min_points of their usable points land on the other's depth (both directions) and more than
    verify_max_front of them lie in space the other saw empty. `score` pools a camera's partners, so a camera that is
    wrong together with some of them (a group turned as one) passes on their agreement although one partner's depth
    rules it out (plain-people seed 35: 12-15 % against the reference camera, pooled 0.7 %). At right poses the
    largest share was 2.6 % (1126 pairs of 46 calibrated rooms)."""
    out = []
    for a, k in enumerate(cams):
        for j in cams[a + 1 :]:
            Tjk = torch.as_tensor(se3.inverse(T[j]) @ T[k], dtype=torch.float32)
            x, y = _counts(_pair, V, k, j, Tjk, cfg), _counts(_pair, V, j, k, torch.linalg.inv(Tjk), cfg)
            land, front = x[0] + y[0], x[2] + y[2]
            if land >= cfg.verify_min_points and front > cfg.verify_max_front * land:
                out.append((k, j, front / land, land))
    return out


def _floor_error(V: Views, T: np.ndarray, k: int, partners: list[int], cfg: CalibConfig) -> tuple[str, float]:
    """Why the pose puts the floor camera k sees people walk on elsewhere than a partner's floor ('' when it
    does not) and the largest angle between the floors: a room's walls and floor line up under turns that lay the
    floor onto a wall, and where the people do not land on a partner's depth nothing else tells."""
    worst = 0.0
    if V.floor.get(k) is None:
        return "", worst
    nk, dk = V.floor[k]
    for j in partners:
        if j == k or V.floor.get(j) is None:
            continue
        nj, dj = V.floor[j]
        Tjk = se3.inverse(T[j]) @ T[k]
        n = Tjk[:3, :3] @ nk  # k's floor in j's frame: n . x + dk - n . t = 0
        deg = float(np.degrees(np.arccos(np.clip(n @ nj, -1.0, 1.0))))
        dist = abs(dk - n @ Tjk[:3, 3] - dj)
        worst = max(worst, deg)
        if deg > cfg.verify_floor_deg or dist > cfg.verify_floor_dist:
            return (f"it puts the floor the people walk on {deg:.1f} deg / {100 * dist:.0f} cm away from where camera {j} sees it "
                    f"(allowed {cfg.verify_floor_deg:g} deg / {100 * cfg.verify_floor_dist:g} cm)"), worst
    return "", worst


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
    note: str = ""  # how a tie within the margin was settled (_people_tie)

    def summary(self) -> str:
        if self.best is None:
            return self.reason
        m = "" if not np.isfinite(self.margin) else f", margin {self.margin:.2f} over the runner-up"
        return f"{self.source}: {self.best.short()}{m}"


def distinct(A: np.ndarray, B: np.ndarray, cfg: CalibConfig) -> bool:
    rot, tr = se3.pose_error(A, B)
    return bool(rot > cfg.verify_distinct_deg or tr > cfg.verify_distinct_t)


def _people_tie(order: list[Candidate], cfg: CalibConfig) -> tuple[Candidate, str]:
    """(winner, note) of candidates sorted by score: the best, or -- where distinct poses explain the static depth
    within the margin -- the passing one under which the people coincide: its moving points land on the partners'
    moving points of the same frame, at their depth (Score.dyn_agree), at least verify_min_dyn_points of them and
    verify_people_ratio times as many as under any other pose within the margin. A person cannot be in two places
    at once: a bare room's turns line up its walls, not the people (plain-people seed 9's cam04: the
    truth's 19 016 vs 0 for its 180-deg turn, scores 0.989 vs 0.993)."""
    best = order[0]
    tied = [c for c in order if best.score.score - c.score.score < cfg.verify_margin and c.score.landed >= cfg.verify_min_points]
    if not best.score.passed or not any(distinct(c.T, best.T, cfg) for c in tied):
        return best, ""
    top = max((c for c in tied if c.score.passed), key=lambda c: c.score.dyn_agree)
    rest = max((c.score.dyn_agree for c in tied if distinct(c.T, top.T, cfg)), default=0)
    if top.score.dyn_agree < cfg.verify_min_dyn_points or top.score.dyn_agree < cfg.verify_people_ratio * rest:
        return best, ""
    return top, (f"a tie within the margin settled by the people: under {top.source} {top.score.dyn_agree} of their points coincide "
                 f"with the partners' in the same frames, under any other pose at most {rest}")


def choose(V: Views, T: np.ndarray, k: int, partners: list[int], cands: list[Candidate], cfg: CalibConfig,
           cache: dict | None = None) -> Decision:
    """Score every candidate pose of camera k; accept the best only if it passes and beats the best *distinct*
    runner-up by verify_margin. Two distinct candidates within the margin: ambiguous (reported, not placed).
    `cache`: scores by (k, pose, partners) for a caller whose placed partners' poses do not change."""
    if not cands:
        return Decision(None, False, "", float("nan"), None, "no prior proposed a pose for it")
    Tk = T.copy()
    for c in cands:
        key = (k, np.asarray(c.T).tobytes(), tuple(partners))
        if cache is None or key not in cache:
            Tk[k] = c.T
            s = score(V, Tk, k, partners, cfg)
            if cache is None:
                c.score = s
                continue
            cache[key] = s
        c.score = dataclasses.replace(cache[key])  # a copy: callers edit the reason
    order = sorted(cands, key=lambda c: -c.score.score)
    # A given pose (rig.yaml, a prior file) that passes and is not distinct from the best, within the margin, is kept:
    # the verification cannot tell poses a few cm apart, so a keypoint edge must not replace it by a hair of score.
    given = next((c for c in order if c.source in ("rig", "file") and c.score.passed and not distinct(c.T, order[0].T, cfg)
                  and order[0].score.score - c.score.score < cfg.verify_margin), None)
    if given is not None:
        order = [given] + [c for c in order if c is not given]
    best, note = _people_tie(order, cfg)
    if best is not order[0]:
        order = [best] + [c for c in order if c is not best]
    rival = next((c for c in order[1:] if distinct(c.T, best.T, cfg)), None)
    margin = best.score.score - rival.score.score if rival is not None else float("nan")
    d = Decision(best.T, False, best.source, margin, best.score, "", order, note=note)
    if note:
        d.accepted = True
    elif not best.score.passed:
        d.reason = f"no candidate pose passes verification; best ({best.source}): {best.score.reason}"
    elif rival is not None and rival.score.landed >= cfg.verify_min_points and margin < cfg.verify_margin:
        # A rival within the margin explains the depth as well whether or not it clears a threshold by a hair.
        deg, dist = se3.pose_error(best.T, rival.T)
        d.reason = (f"ambiguous: two registrations {deg:.0f} deg / {dist:.2f} m apart explain the depth equally well "
                    f"(scores {best.score.score:.2f} {best.source} vs {rival.score.score:.2f} {rival.source}, margin {margin:.2f} "
                    f"< {cfg.verify_margin:g}); give a rough pose in rig.yaml")
    else:
        d.accepted = True
    return d
