"""Static refinement (offline): outer rounds of dense re-association around the joint solve of Eq. 8,
then per-camera statistics and the failure checks (a camera is reported, never silently placed)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from spark_cli.calib import dense
from spark_cli.calib.features import PairMatches
from spark_cli.calib.solver import Matches, Problem, information, solve, sqrt_info
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3
from spark_cli.rig.reader import Frame


def creep(steps: list[np.ndarray], cap: float = 0.95) -> float:
    """How much farther an iteration goes that made these last steps (vectors, oldest first) in one direction with
    shrinking length: the geometric tail |d| q / (1 - q), q the steps' ratio (at most `cap`: a creep that does not
    slow down counts as 19 more steps). 0 when the steps are fewer than 3 (two that happen to line up are noise: a
    settled 6-camera ring's last two 0.07 / 0.11 mm steps gave 2 mm) or turn (> 45 deg: settling, not creeping)."""
    if len(steps) < 3:
        return 0.0
    L = [float(np.linalg.norm(d)) for d in steps]
    if min(L) <= 0 or any(a @ b < np.cos(np.pi / 4) * la * lb for a, b, la, lb in zip(steps, steps[1:], L, L[1:])):
        return 0.0
    q = min((L[-1] / L[0]) ** (1.0 / (len(L) - 1)), cap)
    return L[-1] * q / (1.0 - q)


def dense_planar(cfg: CalibConfig) -> tuple[float, float, float]:
    """dense.prepare's planarity test from the config."""
    return cfg.dense_planar_sigmas, cfg.depth_sigma0, cfg.depth_sigma2


def ordered_pairs(cams: list[int]) -> list[tuple[int, int]]:
    return [(i, j) for i in cams for j in cams if i != j]


def prior_sqrt_infos(prior_covs: list, n: int, cfg: CalibConfig) -> np.ndarray:
    L = np.tile(np.eye(6), (n, 1, 1))
    for k in range(n):
        C = prior_covs[k] if prior_covs[k] is not None else np.zeros((6, 6))
        L[k] = sqrt_info(C, np.radians(cfg.prior_sigma_rot_deg), cfg.prior_sigma_t)
    return L


def gate_schedule(start: float, end: float, n: int) -> list[float]:
    return list(np.geomspace(start, end, max(n, 1))) if n > 1 else [end]


def associate_all(views: list[dense.DepthViews], T: np.ndarray, pairs, gate: float, cfg: CalibConfig) -> dense.Associations:
    parts = [dense.associate(v, T, pairs, gate, cfg.depth_sigma0, cfg.depth_sigma2) for v in views]
    return dense.Associations(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("i", "j", "p", "q", "n", "sigma")))


def gate_matches(m: Matches, T: np.ndarray, gate: float, cfg: CalibConfig, gate_sigmas: float = 3.0) -> Matches:
    """The keypoint matches that agree with the poses T: lifted points within max(gate, 3 sigma) of each other in
    the reference frame, like the dense association's gate. A RANSAC edge can be wrong (a pair with little overlap
    whose inliers fit a look-alike); its matches then project far off, or behind the camera, where the reprojection
    residual is ~1e8 and its gradient swamped the whole solve (the poses stopped moving: 0.3 deg / 11 mm left)."""
    Xi = np.einsum("mij,mj->mi", T[m.i, :3, :3], m.p_i) + T[m.i, :3, 3]
    Xj = np.einsum("mij,mj->mi", T[m.j, :3, :3], m.p_j) + T[m.j, :3, 3]
    sig = lambda z: dense.depth_sigma(torch.from_numpy(np.asarray(z, np.float64)), cfg.depth_sigma0, cfg.depth_sigma2).numpy()
    tol = np.maximum(gate, gate_sigmas * np.hypot(sig(m.p_i[:, 2]), sig(m.p_j[:, 2])))
    k = np.linalg.norm(Xi - Xj, axis=1) < tol
    return Matches(m.i[k], m.j[k], m.uv_i[k], m.uv_j[k], m.p_i[k], m.p_j[k])


@dataclass
class CameraStats:
    residual_mm: float  # median |point-to-plane| over its associations
    rms_mm: float
    inliers: int  # dense associations with any partner (all frames)
    matches: int  # RANSAC-inlier keypoint matches used in L_geo
    sigma_rot_deg: float  # 1-sigma rotation uncertainty (largest axis) of the joint solution
    sigma_t_mm: float  # 1-sigma translation uncertainty (largest axis)
    geo_sigma_rot_deg: float  # same from the geometric terms alone (degeneracy check)
    geo_sigma_t_mm: float
    norm_residual: float = float("nan")  # median |point-to-plane| / the pair's noise sigma (~0.5-1 where the model fits)
    weak_axis: tuple = (0.0, 0.0, 0.0)  # reference-frame direction of the largest geometric translation uncertainty
    creep: tuple = (0.0, 0.0)  # (deg, mm) the refinement would still creep, extrapolated from its last rounds (refine.creep)


def _sigmas(C: np.ndarray) -> tuple[float, float]:
    return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0)))), float(1000 * np.sqrt(max(np.linalg.eigvalsh(C[3:, 3:]).max(), 0.0)))


def camera_stats(k: int, assoc: dense.Associations, T: np.ndarray, n_matches: int, cov: np.ndarray, H_geo: np.ndarray) -> CameraStats:
    sel = (assoc.i == k) | (assoc.j == k)
    if sel.any():
        X = np.einsum("mij,mj->mi", T[assoc.i[sel], :3, :3], assoc.p[sel]) + T[assoc.i[sel], :3, 3]
        Q = np.einsum("mij,mj->mi", T[assoc.j[sel], :3, :3], assoc.q[sel]) + T[assoc.j[sel], :3, 3]
        nw = np.einsum("mij,mj->mi", T[assoc.j[sel], :3, :3], assoc.n[sel])
        r = np.abs((nw * (X - Q)).sum(1)) * 1000
        med, rms = float(np.median(r)), float(np.sqrt(np.mean(r**2)))
        nres = float(np.median(r / (1000 * assoc.sigma[sel])))
    else:
        med = rms = nres = float("nan")
    sr, st = _sigmas(cov)
    axis = (0.0, 0.0, 0.0)
    try:
        Cg = np.linalg.inv(H_geo + 1e-12 * np.eye(6))
        gr, gt = _sigmas(Cg)
        w, V = np.linalg.eigh(Cg[3:, 3:])
        axis = tuple(float(x) for x in np.round(V[:, -1] * np.sign(V[np.argmax(np.abs(V[:, -1])), -1]), 2))
    except np.linalg.LinAlgError:
        gr = gt = float("inf")
    return CameraStats(med, rms, int(sel.sum()), n_matches, sr, st, gr, gt, nres, axis)


def photo_failures(frame: Frame, T: np.ndarray, cams: list[int], ref: int, assoc: dense.Associations, cfg: CalibConfig) -> dict:
    """Cameras whose final pose the colors contradict: {cam: reason}.

    A pose is verified when its overlap with an already verified camera (starting from the reference) also
    agrees photometrically (NCC >= photo_min_ncc), so a group of cameras that are wrong together cannot vouch
    for each other. Partners are tried in order of dense support (lazy: a right rig costs ~N-1 pair checks).
    A camera without any textured overlap cannot be checked and is kept (the dense checks still apply).
    """
    from spark_cli.calib.photometric import pair_ncc, step_for

    step = step_for(frame)
    cache: dict = {}

    def ncc(a, b):
        key = (min(a, b), max(a, b))
        if key not in cache:
            i, j = key
            cache[key] = pair_ncc(frame, np.linalg.inv(T[i]) @ T[j], i, j, step=step).ncc
        return cache[key]

    i, j = np.asarray(assoc.i, np.int64), np.asarray(assoc.j, np.int64)
    pairs, counts = np.unique(np.stack([np.minimum(i, j), np.maximum(i, j)], 1).reshape(-1, 2), axis=0, return_counts=True)
    support = {(int(a), int(b)): int(c) for (a, b), c in zip(pairs, counts)}  # associations per unordered pair
    ok, todo, changed = {ref}, [k for k in cams if k != ref], True
    while changed and todo:
        changed = False
        for k in list(todo):
            for p in sorted(ok, key=lambda p: -support.get((min(k, p), max(k, p)), 0)):
                if support.get((min(k, p), max(k, p)), 0) == 0:
                    continue
                v = ncc(k, p)
                if np.isfinite(v) and v >= cfg.photo_min_ncc:
                    ok.add(k)
                    todo.remove(k)
                    changed = True
                    break
    bad = {}
    for k in todo:
        vals = {p: ncc(k, p) for p in cams if p != k}
        vals = {p: v for p, v in vals.items() if np.isfinite(v)}
        if vals:
            p = max(vals, key=vals.get)
            bad[k] = (f"its colors disagree with the overlapping cameras' at the solved pose (best NCC {vals[p]:.2f} with {frame.cameras[p].id}, "
                      f"need {cfg.photo_min_ncc} with a verified one): the depth matched under a wrong (e.g. symmetric) pose")
    return bad


def refine_static(frames: list[Frame], T: np.ndarray, active: list[int], ref: int, prior_poses: np.ndarray, prior_covs: list,
                  matches: list[PairMatches], cfg: CalibConfig, variant: str, photo: bool = False,
                  fixed: tuple = (), prepared: dict | None = None) -> tuple[np.ndarray, dict, dict, dense.Associations]:
    """Joint solve over `frames` (static rig). Returns poses, per-camera stats, failures {cam: reason}, final associations.
    `fixed`: cameras that take part (associations) but keep their pose (like the reference).
    `prepared`: the caller's cache of the frames' depth views, for solves over the same frames (runner.resolve_ties:
    the same views, drawn from the same seed, as preparing them again).

    photo: color is registered to depth; a camera must also pass the photometric check (photo_failures)."""
    n = len(T)
    K = frames[0].K
    device = dense.resolve_device(cfg.device)
    key = (tuple(id(f) for f in frames), cfg.seed, cfg.dense_samples, device)
    views = None if prepared is None else prepared.get(key)
    if views is None:
        rng = np.random.default_rng(cfg.seed)
        views = [dense.prepare(f.depth, K, cfg.dense_samples, rng, device=device, planar=dense_planar(cfg)) for f in frames]
        if prepared is not None:
            prepared[key] = views
    L_prior = prior_sqrt_infos(prior_covs, n, cfg)
    failed: dict[int, str] = {}
    T = T.copy()
    lam = 0.0 if variant in ("no_geo", "prior") else cfg.lambda_geo

    def matches_of(cams, gate=None):
        keep = [m for m in matches if m.i in cams and m.j in cams]
        if not keep or cfg.sparse_weight <= 0:
            return None
        m = Matches.from_pairs(keep)
        return m if gate is None else gate_matches(m, T, gate, cfg)

    def run_rounds(cams, gates, converge=0):
        """Association + solve per gate, then up to `converge` more rounds at the last gate until no camera moves
        more than converge_rot_deg / converge_t in a round (re-association is ICP-like: a fixed number of
        rounds stops early in a shallow valley, and where it stops depends on the start)."""
        nonlocal T, creeps
        free = [k for k in cams if k != ref and k not in fixed]
        sol = None
        last = []  # per round at the last gate: {camera: (rotation step rotvec, translation step)}
        for r, gate in enumerate(list(gates) + [gates[-1]] * converge):
            assoc = associate_all(views, T, ordered_pairs(cams), gate, cfg)
            pb = Problem(T, free, K, matches_of(cams, gate), assoc, prior_poses, L_prior, lam=lam, sigma_px=cfg.sigma_px / max(cfg.sparse_weight, 1e-9),
                         robust_k=cfg.robust_k)
            if variant == "prior":
                break
            sol = solve(pb, cfg.max_nfev, cfg.solver)
            rot, tr = se3.pose_error(sol.T[free], T[free]) if free else (np.zeros(1), np.zeros(1))
            steps = {k: (Rotation.from_matrix(sol.T[k][:3, :3] @ T[k][:3, :3].T).as_rotvec(), sol.T[k][:3, 3] - T[k][:3, 3]) for k in free}
            T = sol.T
            if r >= len(gates) - 1:
                last.append(steps)
                if rot.max() < cfg.converge_rot_deg and tr.max() < cfg.converge_t:
                    break
        # Still creeping at the last gate (where the rounds stopped, for either reason): how much farther would it go?
        creeps = {k: (float(np.degrees(creep([st[k][0] for st in last[-3:]]))), 1000 * creep([st[k][1] for st in last[-3:]])) for k in free}
        return sol

    cams = list(active)
    creeps: dict[int, tuple[float, float]] = {}  # (deg, mm) per camera, of the last run_rounds
    sol = run_rounds(cams, gate_schedule(cfg.dense_dist_start, cfg.dense_dist_end, cfg.outer_iters), cfg.converge_rounds)
    # Failure checks at the final pose, with the final gate; failed cameras leave and the rest is solved again.
    for _ in range(2):
        free = [k for k in cams if k != ref and k not in fixed]
        assoc = associate_all(views, T, ordered_pairs(cams), cfg.dense_dist_end, cfg)
        H = information(Problem(T, free, K, matches_of(cams, cfg.dense_dist_end), assoc, lam=1.0, sigma_px=cfg.sigma_px, robust_k=cfg.robust_k))
        bad = {}
        for k in free:
            st = camera_stats(k, assoc, T, 0, np.zeros((6, 6)), H[k])
            if st.inliers < cfg.min_dense_inliers:
                bad[k] = f"its depth agrees with the other cameras at only {st.inliers} sampled points (< {cfg.min_dense_inliers}): no reliable overlap"
            elif st.geo_sigma_rot_deg > cfg.max_sigma_rot_deg or st.geo_sigma_t_mm > 1000 * cfg.max_sigma_t:
                bad[k] = (f"the overlapping geometry does not pin its pose down (uncertainty {st.geo_sigma_rot_deg:.2g} deg / "
                          f"{st.geo_sigma_t_mm:.3g} mm; e.g. a single plane or too little texture)")
        if photo and cfg.photo_min_ncc > 0 and not bad:
            bad = photo_failures(frames[0], T, cams, ref, assoc, cfg)
        if not bad:
            break
        assoc = None  # cameras left (the rest solved again): associated again below
        failed.update(bad)
        cams = [k for k in cams if k not in bad]
        if variant != "prior":
            sol = run_rounds(cams, [cfg.dense_dist_end], cfg.converge_rounds)
    free = [k for k in cams if k != ref and k not in fixed]
    if assoc is None:
        assoc = associate_all(views, T, ordered_pairs(cams), cfg.dense_dist_end, cfg)
        H = information(Problem(T, free, K, matches_of(cams, cfg.dense_dist_end), assoc, lam=1.0, sigma_px=cfg.sigma_px, robust_k=cfg.robust_k))
    cov = sol.cov if sol is not None else np.zeros((n, 6, 6))
    if sol is None:  # prior only: the prior's own uncertainty
        for k in free:
            cov[k] = np.linalg.inv(L_prior[k].T @ L_prior[k])
    mf = matches_of(cams, cfg.dense_dist_end)  # the matches the final pose agrees with (those the solve used)
    nm = {k: 0 if mf is None else int(((mf.i == k) | (mf.j == k)).sum()) for k in cams}
    stats = {k: dataclasses.replace(camera_stats(k, assoc, T, nm[k], cov[k], H[k]), creep=creeps.get(k, (0.0, 0.0))) for k in cams}
    return T, stats, failed, assoc
