"""Independent checks of a set of extrinsics against the depth: cross-view surface gap and pairwise ICP.

Used where the "reference" poses of a data set are not truth (virtual rigs from real recordings): two pose
sets are compared by how well the cameras' surfaces agree, and by where an independent point-to-plane ICP
(Open3D, full-resolution voxelized clouds) started from either set ends.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from spark_cli.geometry import se3
from spark_cli.geometry.projection import unproject_points
from spark_cli.rig.reader import Frame


def _points(frame: Frame, k: int, stride: int) -> np.ndarray:
    d = frame.depth[k][::stride, ::stride]
    v, u = np.nonzero(d > 0)
    return unproject_points(u * stride, v * stride, d[v, u].astype(np.float64), frame.cameras[k].intrinsics.K)


def surface_gap(frame: Frame, poses: np.ndarray, cams: list[int], voxel: float = 0.01, near: float = 0.05, stride: int = 2) -> float:
    """Median distance (mm) from each camera's voxelized points to every other camera's, over overlapping
    points only (closer than `near`). poses (len(cams),4,4) in any common frame."""
    clouds = []
    for k, T in zip(cams, poses):
        p = se3.apply(T, _points(frame, k, stride))
        _, keep = np.unique(np.floor(p / voxel).astype(np.int64), axis=0, return_index=True)
        clouds.append(p[keep])
    trees = [cKDTree(c) for c in clouds]
    gaps = []
    for a in range(len(clouds)):
        for b in range(len(clouds)):
            if a != b:
                dist, _ = trees[b].query(clouds[a], distance_upper_bound=near)
                gaps.append(dist[np.isfinite(dist)])
    g = np.concatenate(gaps) if gaps else np.zeros(0)
    return float(1000 * np.median(g)) if len(g) else float("nan")


def pair_icp(frame: Frame, i: int, j: int, T_ij: np.ndarray, voxel: float = 0.01) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP of camera j's cloud onto camera i's from the start T_ij (T_i^-1 T_j), coarse to fine
    (5, 2, 1 cm). Returns the final T_ij and the overlap fitness at 2 cm."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pcs = []
    for k in (i, j):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_points(frame, k, 1))).voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=30))
        pcs.append(pc)
    T = np.asarray(T_ij, dtype=np.float64)
    for dist in (0.05, 0.02, 0.01):
        T = reg.registration_icp(pcs[1], pcs[0], dist, T, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(max_iteration=50)).transformation
    fit = reg.evaluate_registration(pcs[1], pcs[0], 0.02, T).fitness
    return np.asarray(T), float(fit)
