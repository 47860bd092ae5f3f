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
from spark_cli.calib.rigidfit import fit_covariance, ransac_rigid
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


def _o3d_cloud(depth: np.ndarray, K: np.ndarray, voxel: float):
    import open3d as o3d

    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pts = unproject_points(u, v, z, K)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2.5, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 5, max_nn=100))
    return pc, fpfh


def _distinct(A: np.ndarray, B: np.ndarray, deg: float = 5.0, dist: float = 0.1) -> bool:
    rot, tr = se3.pose_error(A, B)
    return rot > deg or tr > dist


def geometric_edges(frame: Frame, cams: list[int], pairs: list[tuple[int, int]], cfg: CalibConfig, photo: bool = False,
                    rejected: dict | None = None) -> list[Edge]:
    """Depth-only pairwise registration (FPFH + RANSAC, then point-to-plane ICP), Open3D.

    A rectangular room also lines up under 90/180-degree turns (walls, floor), with small residuals and
    thousands of correspondences, so one RANSAC answer is not trusted: `geo_hypotheses` restarts are refined
    and compared. With `photo` (color registered to depth) a solution must also pass the photometric check
    (calib/photometric.py); a pair where a clearly different solution is supported almost as well is
    ambiguous and gives no edge. `rejected` collects {(i, j): reason} for the pairs left out.
    """
    import open3d as o3d

    from spark_cli.calib.photometric import pair_ncc, step_for

    reg = o3d.pipelines.registration
    clouds = {c: _o3d_cloud(frame.depth[c], frame.cameras[c].intrinsics.K, cfg.geo_voxel) for c in cams}
    edges = []
    for i, j in pairs:
        (pi, fi), (pj, fj) = clouds[i], clouds[j]
        if len(pi.points) < 50 or len(pj.points) < 50:
            continue
        d = cfg.geo_voxel * 1.5
        hyps = []  # (T_ij, support, icp result)
        for h in range(max(1, cfg.geo_hypotheses)):
            o3d.utility.random.seed(cfg.seed + h)
            ran = reg.registration_ransac_based_on_feature_matching(
                pj, pi, fj, fi, True, d, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
                reg.RANSACConvergenceCriteria(cfg.geo_ransac_iterations, 0.999))
            icp = reg.registration_icp(pj, pi, cfg.geo_voxel, ran.transformation, reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(max_iteration=50))
            icp = reg.registration_icp(pj, pi, cfg.geo_voxel * 0.5, icp.transformation, reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(max_iteration=30))
            if icp.fitness < cfg.geo_min_fitness or len(icp.correspondence_set) < cfg.min_inliers:
                continue
            T = np.asarray(icp.transformation).copy()
            if all(_distinct(T, o[0]) for o in hyps):
                hyps.append((T, float(len(icp.correspondence_set)), icp))
        if not hyps:
            continue
        ncc = {}
        if photo and cfg.photo_min_ncc > 0:
            for h, (T, _, _) in enumerate(hyps):
                ncc[h] = pair_ncc(frame, T, i, j, step=step_for(frame)).ncc
            ok = [h for h in range(len(hyps)) if np.isfinite(ncc[h]) and ncc[h] >= cfg.photo_min_ncc]
            if not ok:
                if rejected is not None:
                    rejected[(i, j)] = ("depth-only registration found only solution(s) whose colors disagree "
                                        f"(NCC {', '.join(f'{ncc[h]:.2f}' for h in range(len(hyps)))} < {cfg.photo_min_ncc}): "
                                        "a symmetric match of the room, not the true pose")
                continue
        else:
            ok = list(range(len(hyps)))
        best = max(ok, key=lambda h: hyps[h][1])
        rivals = [h for h in ok if h != best and hyps[h][1] >= cfg.geo_ambiguity * hyps[best][1]]
        if rivals:
            if rejected is not None:
                rejected[(i, j)] = (f"ambiguous depth-only registration: {len(rivals) + 1} clearly different solutions with similar support "
                                    f"({', '.join(str(int(hyps[h][1])) for h in [best] + rivals)} correspondences)")
            continue
        T, support, icp = hyps[best]
        corr = np.asarray(icp.correspondence_set)
        q = np.asarray(pi.points)[corr[:, 1]]
        edges.append(Edge(i, j, T, support, fit_covariance(q, max(icp.inlier_rmse, 1e-3)), "geometric"))
    return edges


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
        # Keep matches that agree with the pair's median (rejects wrong matches) and weigh pairs by support.
        med = np.median(s)
        est.append(s[np.abs(s - med) < 0.2 * abs(med) + 1e-6])
    if not est:
        return None
    return float(np.median(np.concatenate(est)))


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
