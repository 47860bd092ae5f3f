"""Cross-view photometric check of a relative pose: do the overlapping depth points also look the same?

Depth alone is ambiguous in a rectangular room: walls and floor also line up under 90/180-degree turns,
with small residuals and thousands of "inliers". The colors of those points do not (different walls carry
different texture). With color registered to depth, the normalized cross-correlation (NCC, gain/offset
invariant) of the gray values at geometrically agreeing points separates the two: measured on the 4-camera
dynamic ring, right poses 0.33-0.63, the 90/180-degree symmetric solutions -0.03-0.13.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spark_cli.geometry.projection import backproject, project
from spark_cli.rig.reader import Frame


@dataclass
class PhotoScore:
    overlap: int  # source points landing on agreeing target depth
    ncc: float  # NCC of gray values at those points (NaN: too few points or no texture)


def gray(frame: Frame, k: int) -> torch.Tensor:
    c = torch.as_tensor(frame.color[k], dtype=torch.float32)
    return c @ torch.tensor([0.299, 0.587, 0.114])


def pair_score(frame: Frame, T_ij: np.ndarray, i: int, j: int, step: int = 2, tol: float = 0.03, rel: float = 0.02,
               min_points: int = 200) -> PhotoScore:
    """Points of camera j (every `step`-th pixel) moved into i by T_ij (= T_i^-1 T_j), kept where i's depth agrees
    within tol + rel * z; NCC of their gray values in both images."""
    Dj = torch.as_tensor(frame.depth[j][::step, ::step], dtype=torch.float32)
    Kj = torch.as_tensor(frame.K[j], dtype=torch.float32).clone()
    Kj[:2] /= step  # pixel m of the strided map is pixel step*m of the original
    P = backproject(Dj[None], Kj[None])[0].reshape(-1, 3)
    ok = P[:, 2] > 0
    T = torch.as_tensor(T_ij, dtype=torch.float32)
    Q = P @ T[:3, :3].T + T[:3, 3]
    Di = torch.as_tensor(frame.depth[i], dtype=torch.float32)
    H, W = Di.shape
    u, v, z = project(Q[None], torch.as_tensor(frame.K[i], dtype=torch.float32)[None])
    c, r = torch.round(u[0]).long(), torch.round(v[0]).long()
    ok &= (z[0] > 0.05) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
    zi = Di[r.clamp(0, H - 1), c.clamp(0, W - 1)]
    ok &= (zi > 0) & ((zi - z[0]).abs() < tol + rel * zi)
    n = int(ok.sum())
    if n < min_points:
        return PhotoScore(n, float("nan"))
    gi = gray(frame, i)[r[ok], c[ok]]
    hs, ws = Dj.shape
    vv, uu = torch.div(torch.nonzero(ok).squeeze(1), ws, rounding_mode="floor"), torch.nonzero(ok).squeeze(1) % ws
    gj = gray(frame, j)[vv * step, uu * step]
    a, b = gi - gi.mean(), gj - gj.mean()
    den = float(torch.sqrt((a * a).sum() * (b * b).sum()))
    if den < 1e-6 * n or float(a.std()) < 2.0 or float(b.std()) < 2.0:  # untextured overlap: says nothing
        return PhotoScore(n, float("nan"))
    return PhotoScore(n, float((a * b).sum()) / den)


def pair_ncc(frame: Frame, T_ij: np.ndarray, i: int, j: int, **kw) -> PhotoScore:
    """Both directions of pair_score, pooled: the smaller overlap and the smaller NCC (both must look alike)."""
    a = pair_score(frame, T_ij, i, j, **kw)
    b = pair_score(frame, np.linalg.inv(T_ij), j, i, **kw)
    vals = [s.ncc for s in (a, b) if np.isfinite(s.ncc)]
    return PhotoScore(min(a.overlap, b.overlap), min(vals) if vals else float("nan"))


def camera_scores(frame: Frame, T: np.ndarray, k: int, partners: list[int], **kw) -> dict[int, PhotoScore]:
    """Scores of camera k against each partner at poses T (N,4,4) (indexed like the frame's cameras)."""
    return {p: pair_ncc(frame, np.linalg.inv(T[p]) @ T[k], p, k, **kw) for p in partners}


def step_for(frame: Frame) -> int:
    """Pixel stride giving about 160 px wide maps: enough points for the NCC, cheap."""
    return max(1, frame.depth[0].shape[1] // 160)
