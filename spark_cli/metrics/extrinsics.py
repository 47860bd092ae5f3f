"""Extrinsic accuracy and stability (paper Tables I/II): rotation deg / translation mm / frame-to-frame change.

Poses are compared relative to the reference camera, inv(T_ref) T_i, so a global choice of world frame
(the gauge) never shows up as error. The reference camera's own error is 0 by construction and is left out
of the aggregates.
"""

from __future__ import annotations

import numpy as np

from spark_cli.geometry import se3


def relative_series(series: np.ndarray, ref: int) -> np.ndarray:
    """(F,N,4,4) camera-to-world poses -> the same poses expressed in camera `ref`'s frame, per frame."""
    return se3.inverse(series[:, ref])[:, None] @ series


def angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees (batched), atan2 form: exact 0 for identical poses, where arccos of the
    trace loses ~1e-6 deg to rounding."""
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(w, axis=-1), c))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and translation (m) difference of poses (batched)."""
    D = se3.inverse(T_gt) @ T_est
    return angle_deg(D[..., :3, :3]), np.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1)


def _summary(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size == 0:
        return {"mean": None, "median": None, "max": None}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "max": float(x.max())}


def stability(series: np.ndarray, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame change of each camera's relative estimate: (F-1,N) degrees and (F-1,N) metres."""
    rel = relative_series(np.asarray(series, dtype=np.float64), ref)
    if len(rel) < 2:
        n = rel.shape[1]
        return np.zeros((0, n)), np.zeros((0, n))
    return pose_error(rel[1:], rel[:-1])


def extrinsic_errors(est: np.ndarray, gt: np.ndarray | None, cam_ids: list[str], ref: int = 0) -> dict:
    """Errors of estimated poses against ground truth, both (F,N,4,4) over the same frames and cameras.

    `gt` may be None (rig without ground truth): only stability is computed then.
    Returns per-camera series (deg, mm) and mean/median/max over non-reference cameras and frames.
    """
    est = np.asarray(est, dtype=np.float64)
    others = [i for i in range(len(cam_ids)) if i != ref]
    d_rot, d_tr = stability(est, ref)
    out = {
        "ref": cam_ids[ref],
        "cameras": list(cam_ids),
        "stability_deg": _summary(d_rot[:, others]),
        "stability_mm": _summary(d_tr[:, others] * 1000.0),
    }
    if gt is None:
        return out
    gt = np.asarray(gt, dtype=np.float64)
    rot, tr = pose_error(relative_series(est, ref), relative_series(gt, ref))  # (F,N) deg, m
    g_rot, g_tr = stability(gt, ref)
    out.update(
        {
            "rot_deg": _summary(rot[:, others]),
            "trans_mm": _summary(tr[:, others] * 1000.0),
            "per_camera": {
                c: {"rot_deg": _summary(rot[:, i]), "trans_mm": _summary(tr[:, i] * 1000.0)} for i, c in enumerate(cam_ids) if i != ref
            },
            "series_rot_deg": rot.tolist(),  # (F,N), for the per-frame plot
            "series_trans_mm": (tr * 1000.0).tolist(),
            # The true rig motion over the same frames: stability above includes it (e.g. a bumped camera).
            "gt_motion_deg": _summary(g_rot[:, others]),
            "gt_motion_mm": _summary(g_tr[:, others] * 1000.0),
            # positions k where some camera truly moved between evaluated frames k and k+1 (a bump)
            "gt_moves": [int(k) for k in np.flatnonzero((g_rot[:, others] > 1e-4).any(axis=1) | (g_tr[:, others] > 1e-6).any(axis=1))],
        }
    )
    return out
