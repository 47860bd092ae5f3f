"""The prior T_hat of Eq. 3-4 (the paper's network prediction), from one of four sources.

features   keypoints lifted by registered depth, pairwise RANSAC rigid fits, maximum-inlier spanning tree.
geometric  depth only: FPFH + RANSAC global registration, then point-to-plane ICP (Open3D), spanning tree.
file       poses predicted by an external network (VGGT, MapAnything, Depth-Anything-3), up to scale,
           made metric with the rig's depth (see load_pose_file for the accepted format).
rig        the extrinsics stored in rig.yaml (possibly outdated).
All priors are expressed in the reference camera's frame (T_ref = I). Each camera also gets a 6x6
covariance (left increment, rad and m); None marks a camera the prior could not place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from spark_cli.calib import dense
from spark_cli.calib.features import PairMatches, concat, detect, match_pair, subset
from spark_cli.calib.posegraph import Edge, spanning_tree
from spark_cli.calib.rigidfit import ransac_rigid
from spark_cli.config import CalibConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.geometry.conventions import scale_poses, w2c_to_pose
from spark_cli.geometry.projection import unproject_points
from spark_cli.rig.reader import Frame


@dataclass
class Prior:
    poses: list  # per camera: (4,4) T_ref_cam or None (not placed)
    covs: list  # per camera: (6,6) or None
    source: list  # per camera: which prior placed it
    matches: list[PairMatches] = field(default_factory=list)  # RANSAC-inlier keypoint matches (for L_geo)
    edges: list[Edge] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    reasons: dict = field(default_factory=dict)  # camera index -> why it was not placed
    decisions: dict = field(default_factory=dict)  # camera index -> verify.Decision (which candidate won, by how much)
    guess: dict = field(default_factory=dict)  # camera index -> best-guess pose of a camera not placed


def _pairs(n: int, cams: list[int]) -> list[tuple[int, int]]:
    return [(i, j) for a, i in enumerate(cams) for j in cams[a + 1 :]]


def feature_matches(frames: list[Frame], cams: list[int], cfg: CalibConfig, pairs: list[tuple[int, int]] | None = None) -> list[PairMatches]:
    """Pooled keypoint matches of every camera pair (or of `pairs`) over the given frames (same-frame matches only)."""
    pooled: dict[tuple[int, int], list[PairMatches]] = {}
    for fr in frames:
        kps = {c: detect(fr.color[c], fr.depth[c], fr.cameras[c].intrinsics.K, cfg.feature, cfg.max_features) for c in cams}
        for i, j in (_pairs(len(fr.cameras), cams) if pairs is None else pairs):
            pooled.setdefault((i, j), []).append(match_pair(kps[i], kps[j], i, j, cfg.ratio))
    return [concat(v) for v in pooled.values()]


def feature_edges(matches: list[PairMatches], cfg: CalibConfig) -> tuple[list[Edge], list[PairMatches]]:
    """Robust rigid fit per pair; pairs with enough inliers become pose-graph edges."""
    rng = np.random.default_rng(cfg.seed)
    edges, inl = [], []
    for pm in matches:
        if len(pm) < cfg.min_inliers:
            continue
        fit = ransac_rigid(pm.xyz_j, pm.xyz_i, cfg.ransac_threshold, cfg.ransac_iterations, rng, cfg.min_inliers, cfg.ransac_seeds)
        if fit is None:
            continue
        # Require a spread-out support: inliers on a tiny patch do not fix rotation.
        spread = np.linalg.svd(pm.xyz_i[fit.inliers] - pm.xyz_i[fit.inliers].mean(0), compute_uv=False)
        if spread[1] / np.sqrt(fit.n_inliers) < 0.03:
            continue
        edges.append(Edge(pm.i, pm.j, fit.T, float(fit.n_inliers), fit.cov, "features"))
        inl.append(subset(pm, fit.inliers))
    return edges, inl


@dataclass
class Cloud:
    """A camera's depth as an Open3D cloud (camera frame, voxelized, normals towards the camera); FPFH on demand."""

    pc: object
    pts: np.ndarray  # (M,3)
    voxel: float
    _fpfh: np.ndarray | None = None

    @property
    def fpfh(self) -> np.ndarray:  # (M,33), only the depth-only registration needs it
        if self._fpfh is None:
            import open3d as o3d

            f = o3d.pipelines.registration.compute_fpfh_feature(self.pc, o3d.geometry.KDTreeSearchParamHybrid(radius=self.voxel * 5, max_nn=100))
            self._fpfh = np.asarray(f.data).T.copy()
        return self._fpfh


def cloud_stride(image_width: int, width: int = 320) -> int:
    """`cloud` reads every s-th pixel of each row and column only."""
    return max(1, image_width // width)


def cloud(depth: np.ndarray, K: np.ndarray, voxel: float, width: int = 320) -> Cloud:
    """From every s-th pixel (s: about `width` px wide): the voxel grid keeps ~1 point per voxel anyway."""
    import open3d as o3d

    s = cloud_stride(depth.shape[1], width)
    d = depth[::s, ::s]
    v, u = np.nonzero(d > 0)
    pts = unproject_points(u * s, v * s, d[v, u].astype(np.float64), K)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2.5, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return Cloud(pc, np.asarray(pc.points).copy(), voxel)


def register_pair(ci: Cloud, cj: Cloud, cfg: CalibConfig, seed: int = 0) -> list[np.ndarray]:
    """Depth-only registration of camera j onto camera i: up to geo_hypotheses *distinct* T_ij (T_i^-1 T_j), best
    supported first, each ICP-refined. Several are returned on purpose: a room also lines up under 90/180-degree
    turns, and which hypothesis is right is decided by the verification (calib/verify.py), not by the support.

    RANSAC is batched in torch: geo_ransac_iterations 3-point hypotheses over mutual FPFH nearest neighbours,
    checked for rigid edge lengths, fitted (Kabsch) and counted against every correspondence at once."""
    import torch
    from scipy.spatial import cKDTree

    if len(ci.pts) < 50 or len(cj.pts) < 50:
        return []
    _, a = cKDTree(ci.fpfh).query(cj.fpfh)  # j -> i
    _, b = cKDTree(cj.fpfh).query(ci.fpfh)  # i -> j
    mutual = b[a] == np.arange(len(a))
    J = np.flatnonzero(mutual)
    I = a[J]
    if len(J) < 10:
        return []
    P, Q = torch.as_tensor(cj.pts[J], dtype=torch.float32), torch.as_tensor(ci.pts[I], dtype=torch.float32)
    g = torch.Generator().manual_seed(cfg.seed + seed)
    H = cfg.geo_ransac_iterations
    s = torch.randint(0, len(J), (H, 3), generator=g)
    p, q = P[s], Q[s]  # (H,3,3)
    dp = (p[:, [0, 1, 2]] - p[:, [1, 2, 0]]).norm(dim=-1)
    dq = (q[:, [0, 1, 2]] - q[:, [1, 2, 0]]).norm(dim=-1)
    ok = ((dp - dq).abs() < 0.1 * torch.maximum(dp, dq)).all(1) & (dp > 2 * cfg.geo_voxel).all(1)
    p, q = p[ok], q[ok]
    if len(p) == 0:
        return []
    R, t = kabsch(p, q)
    thr = 1.5 * cfg.geo_voxel
    # Hypotheses are ranked on at most 500 correspondences (the ranking, not the count, matters).
    sub = torch.randperm(len(P), generator=g)[:500]
    Ps, Qs = P[sub], Q[sub]
    inl = torch.zeros(len(R), dtype=torch.long)
    for c0 in range(0, len(R), 1024):  # memory stays flat: (1024, correspondences, 3) at a time
        Rc, tc = R[c0 : c0 + 1024], t[c0 : c0 + 1024]
        inl[c0 : c0 + 1024] = ((Ps[None] @ Rc.transpose(1, 2) + tc[:, None] - Qs[None]).norm(dim=-1) < thr).sum(1)
    order = torch.argsort(inl, descending=True).tolist()
    raw: list[np.ndarray] = []  # the best-supported hypotheses of distinct rotation
    for h in order:
        if inl[h] < min(cfg.min_inliers, len(sub) // 20):
            break
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[h].double().numpy(), t[h].double().numpy()
        # Distinct by rotation: translations sliding along a wall would otherwise fill the list with one solution.
        if all(_distinct(T, o, deg=20.0, dist=np.inf) for o in raw):
            raw.append(T)
        if len(raw) >= cfg.geo_hypotheses:
            break
    out: list[np.ndarray] = []
    for T in raw:
        T = icp(cj, ci, T, cfg)
        if all(_distinct(T, o) for o in out):
            out.append(T)
    return out


def kabsch(p, q):
    """Batched rigid fit (torch): R (B,3,3), t (B,3) with q ~ R p + t for point sets p, q (B,M,3)."""
    import torch

    pm, qm = p.mean(1, keepdim=True), q.mean(1, keepdim=True)
    U, _, Vt = torch.linalg.svd((p - pm).transpose(1, 2) @ (q - qm))
    d = torch.sign(torch.linalg.det(Vt.transpose(1, 2) @ U.transpose(1, 2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], 1))
    R = Vt.transpose(1, 2) @ D @ U.transpose(1, 2)
    return R, qm[:, 0] - (R @ pm[:, 0, :, None])[..., 0]


def icp(src: Cloud, dst, T0: np.ndarray, cfg: CalibConfig, first_gate: float | None = None) -> np.ndarray:
    """Point-to-plane ICP of `src` onto `dst` (a Cloud or an Open3D cloud with normals) from T0, gates 3, 1, 0.5
    voxel: polishes a candidate to ~1 cm before it is verified (the joint solver refines beyond)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    tgt = dst.pc if isinstance(dst, Cloud) else dst
    T = np.asarray(T0, dtype=np.float64)
    gates = ((3.0, 15), (1.0, 15), (0.5, 10))
    if first_gate:
        gates = ((first_gate / cfg.geo_voxel, 15),) + gates
    for gate, it in gates:
        T = reg.registration_icp(src.pc, tgt, gate * cfg.geo_voxel, T, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(1e-4, 1e-4, it)).transformation
    # Open3D reduces over threads in any order (last-bit differences between runs): rounded to 1e-9, the same
    # input gives the same pose (spark run and spark calibrate --online must agree bit for bit).
    return np.round(np.asarray(T), 9)


def merged(clouds: dict, T: np.ndarray, cams: list[int]):
    """One Open3D cloud (with normals) of cameras `cams` at poses T (common frame): the target of `icp`."""
    import open3d as o3d

    out = o3d.geometry.PointCloud()
    for k in cams:
        c = o3d.geometry.PointCloud(clouds[k].pc)
        c.transform(T[k])
        out += c
    return out


def _distinct(A: np.ndarray, B: np.ndarray, deg: float = 5.0, dist: float = 0.1) -> bool:
    rot, tr = se3.pose_error(A, B)
    return rot > deg or tr > dist


def from_edges(n: int, ref: int, edges: list[Edge], cams: list[int]) -> Prior:
    poses, covs, tree = spanning_tree(n, edges, ref)
    src = [None] * n
    src[ref] = "reference"
    adj = {}
    for e in tree:
        adj.setdefault(e.i, []).append(e)
        adj.setdefault(e.j, []).append(e)
    for k in range(n):
        if k != ref and poses[k] is not None:
            src[k] = "+".join(sorted({e.source for e in adj.get(k, [])}))
    reasons = {k: "no camera pair with enough consistent matches links it to the reference (no overlap, or textureless)" for k in cams if poses[k] is None}
    return Prior(poses, covs, src, edges=edges, reasons=reasons)


def rig_prior(frames: list[Frame], ref: int) -> Prior:
    cams = frames[0].cameras
    if cams[ref].T_world_cam is None:
        raise SparkError(f"--prior rig: rig.yaml has no T_world_cam for the reference camera {cams[ref].id}")
    Tinv = se3.inverse(cams[ref].T_world_cam)
    poses = [None if c.T_world_cam is None else Tinv @ c.T_world_cam for c in cams]
    reasons = {k: "rig.yaml has no T_world_cam for it" for k, p in enumerate(poses) if p is None}
    # An outdated calibration is trusted loosely: the floor sigmas of L_net apply.
    return Prior(poses, [None if p is None else np.zeros((6, 6)) for p in poses], ["rig" if p is not None else None for p in poses], reasons=reasons)


def load_pose_file(path: str | Path, cam_ids: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an external network's poses.

    Accepted: .npz or .json with
      extrinsic   (N,3,4) or (N,4,4)   camera poses, any world frame, any scale (required)
      convention  "w2c" (default; VGGT's `extrinsic`) or "c2w"
      cams        (N,) camera ids matching rig.yaml (optional; default: rig order)
      depth       (N,H,W) the network's depth maps in its own scale (optional; gives the metric scale directly)
    Returns T_world_cam (len(cam_ids),4,4) in the file's scale and the depth maps (or None).
    """
    path = Path(path)
    try:
        if path.suffix == ".json":
            doc = json.loads(path.read_text())
        else:
            with np.load(path, allow_pickle=False) as z:
                doc = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise SparkError("prior file not found", path) from None
    except (OSError, ValueError, json.JSONDecodeError) as e:
        raise SparkError(f"cannot read prior file ({type(e).__name__}: {e})", path) from None
    if "extrinsic" not in doc:
        raise SparkError(f"prior file needs key 'extrinsic' (N,3,4) or (N,4,4); has {', '.join(doc)}", path)
    E = np.asarray(doc["extrinsic"], dtype=np.float64)
    if E.ndim != 3 or E.shape[1:] not in ((3, 4), (4, 4)) or not np.all(np.isfinite(E)):
        raise SparkError(f"'extrinsic' must be finite (N,3,4) or (N,4,4), got {E.shape}", path)
    conv = str(np.asarray(doc.get("convention", "w2c")))
    if conv not in ("w2c", "c2w"):
        raise SparkError(f"'convention' must be w2c or c2w, got {conv!r}", path)
    T = w2c_to_pose(E) if conv == "w2c" else se3.make(E[:, :3, :3], E[:, :3, 3])
    ids = [str(c) for c in np.asarray(doc["cams"]).tolist()] if "cams" in doc else None
    depth = np.asarray(doc["depth"], dtype=np.float64) if "depth" in doc else None
    if ids is None:
        if len(T) != len(cam_ids):
            raise SparkError(f"'extrinsic' has {len(T)} poses, the rig selection has {len(cam_ids)} cameras (add 'cams' ids)", path)
        return T, depth
    missing = [c for c in cam_ids if c not in ids]
    if missing:
        raise SparkError(f"prior file has no pose for camera(s) {', '.join(missing)}", path)
    cols = [ids.index(c) for c in cam_ids]
    return T[cols], None if depth is None else depth[cols]


def _scale_from_depth(net_depth: np.ndarray, frame: Frame) -> float | None:
    ratios = []
    for c, d in enumerate(frame.depth):
        nd = cv2.resize(net_depth[c].astype(np.float32), (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST)
        ok = (d > 0) & (nd > 1e-9)
        if ok.sum() > 100:
            ratios.append(d[ok] / nd[ok])
    return float(np.median(np.concatenate(ratios))) if ratios else None


def _scale_from_matches(T: np.ndarray, matches: list[PairMatches]) -> float | None:
    """Metric scale s of the network's translations: p_i = R_ij p_j + s t_ij for matches lifted by metric depth."""
    est = []
    for pm in matches:
        Tij = se3.inverse(T[pm.i]) @ T[pm.j]
        t = Tij[:3, 3]
        if np.linalg.norm(t) < 1e-9 or len(pm) < 10:
            continue
        resid = pm.xyz_i - pm.xyz_j @ Tij[:3, :3].T
        s = resid @ t / (t @ t)
        # Keep matches that agree with the pair's median (rejects wrong matches).
        med = np.median(s)
        est.append(s[np.abs(s - med) < 0.2 * abs(med) + 1e-6])
    if not est:
        return None
    # Pairs with a wrongly placed camera give scattered scales; the right pairs agree with each other: take the
    # pairs' consensus (most pairs within 3 %, weighed by matches), not the median over all matches.
    meds = np.array([np.median(e) for e in est])
    w = np.array([len(e) for e in est], float)
    support = [(w * (np.abs(meds - m) < 0.03 * abs(m))).sum() for m in meds]
    m = meds[int(np.argmax(support))]
    agree = [e for e, x in zip(est, meds) if abs(x - m) < 0.03 * abs(m)]
    return float(np.median(np.concatenate(agree)))


def _scale_from_depth_consistency(T: np.ndarray, frame: Frame, cams: list[int], cfg: CalibConfig) -> float | None:
    """Without registered color or network depth: the scale whose poses make the depth maps agree best."""
    views = dense.prepare(frame.depth, frame.K, 400, np.random.default_rng(cfg.seed), device=dense.resolve_device(cfg.device))
    pairs = [(i, j) for i in cams for j in cams if i != j]
    best, best_s = -1.0, None
    base = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1).max()
    if base < 1e-9:
        return None
    for s in np.exp(np.linspace(np.log(0.05), np.log(20.0), 240)) / base:
        score = np.nanmean(dense.consistency(views, scale_poses(T, s), pairs, 0.03))
        if np.isfinite(score) and score > best:
            best, best_s = score, s
    for s in best_s * np.exp(np.linspace(-0.03, 0.03, 31)):
        score = np.nanmean(dense.consistency(views, scale_poses(T, s), pairs, 0.01))
        if np.isfinite(score) and score > best:
            best, best_s = score, s
    return best_s


def file_prior(path: str | Path, frames: list[Frame], ref: int, cams: list[int], cfg: CalibConfig, matches: list[PairMatches] | None) -> Prior:
    ids = [c.id for c in frames[0].cameras]
    T, net_depth = load_pose_file(path, ids)
    T = se3.inverse(T[ref])[None] @ T  # re-express in the reference camera's frame, still network scale
    if net_depth is not None:
        s, how = _scale_from_depth(net_depth, frames[0]), "median ratio of metric to network depth"
    elif matches:
        s, how = _scale_from_matches(T, matches), "keypoints lifted by metric depth"
    else:
        s, how = _scale_from_depth_consistency(T, frames[0], cams, cfg), "depth-consistency scale search"
    if s is None or not np.isfinite(s) or s <= 0:
        raise SparkError("cannot find the metric scale of the prior poses (no depth overlap between cameras)", path)
    poses = list(scale_poses(T, s))
    note = f"file prior {Path(path).name}: Sim(3) to metric with scale {s:.6g} ({how})"
    return Prior(poses, [np.zeros((6, 6))] * len(poses), ["file"] * len(poses), notes=[note])
