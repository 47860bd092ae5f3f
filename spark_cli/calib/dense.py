"""Dense depth consistency (the dense part of L_geo): projective association of sampled pixels between cameras.

A pixel p of camera i (back-projected with its depth) is moved into camera j with the current poses,
projected, and paired with j's back-projected point q and normal n at that pixel. The residual
n . (T_j^-1 T_i p - q) is point-to-plane; associations are re-made between solver rounds (like ICP),
so no feature is needed and the whole overlapping surface votes. All per-pixel work is torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spark_cli.geometry.projection import backproject, project


@dataclass
class DepthViews:
    """Per-camera back-projected points and normals of one frame (camera frames)."""

    pts: torch.Tensor  # (N,H,W,3)
    normals: torch.Tensor  # (N,H,W,3), zero where invalid
    valid: torch.Tensor  # (N,H,W) bool: depth and normal valid
    K: torch.Tensor  # (N,3,3)
    samples: list[torch.Tensor]  # per camera, flat pixel indices sampled as sources


@dataclass
class Associations:
    """Point-to-plane correspondences, camera frames, flattened over all pairs."""

    i: np.ndarray  # (M,) source camera
    j: np.ndarray  # (M,) target camera
    p: np.ndarray  # (M,3) source point in camera i
    q: np.ndarray  # (M,3) target point in camera j
    n: np.ndarray  # (M,3) target normal in camera j
    sigma: np.ndarray  # (M,) metres, depth noise of the pair

    def __len__(self) -> int:
        return len(self.i)


def depth_sigma(z: torch.Tensor, s0: float, s2: float) -> torch.Tensor:
    """Axial depth noise model sigma(z) = s0 + s2 (z - 0.4)^2 metres (Nguyen et al. 2012 for Kinect)."""
    return s0 + s2 * (z - 0.4).clamp(min=0) ** 2


def prepare(depths: list[np.ndarray], K: np.ndarray, samples: int, rng: np.random.Generator, max_edge: float = 0.05, device: str = "cpu") -> DepthViews:
    """Back-project all cameras of one frame, estimate normals, and draw `samples` valid source pixels per camera."""
    D = torch.as_tensor(np.stack(depths), dtype=torch.float32, device=device)
    Kt = torch.as_tensor(K, dtype=torch.float32, device=device)
    P = backproject(D, Kt)
    # Normals from central differences; invalid at holes and depth edges (relative jump > max_edge).
    dx = P[:, 1:-1, 2:] - P[:, 1:-1, :-2]
    dy = P[:, 2:, 1:-1] - P[:, :-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    z = D[:, 1:-1, 1:-1]
    neigh = torch.stack([D[:, 1:-1, 2:], D[:, 1:-1, :-2], D[:, 2:, 1:-1], D[:, :-2, 1:-1]], dim=0)
    ok = (z > 0) & (neigh.min(0).values > 0) & ((neigh - z).abs().max(0).values < max_edge * z)
    # Orient normals towards the camera.
    flip = (n * P[:, 1:-1, 1:-1]).sum(-1) > 0
    n = torch.where(flip[..., None], -n, n)
    normals = torch.zeros_like(P)
    normals[:, 1:-1, 1:-1] = torch.where(ok[..., None], n, torch.zeros_like(n))
    valid = torch.zeros_like(D, dtype=torch.bool)
    valid[:, 1:-1, 1:-1] = ok
    picks = []
    for c in range(len(depths)):
        idx = torch.nonzero(valid[c].reshape(-1)).squeeze(1)
        if len(idx) > samples:
            sel = torch.as_tensor(rng.choice(len(idx), samples, replace=False), device=idx.device)
            idx = idx[sel]
        picks.append(idx)
    return DepthViews(P, normals, valid, Kt, picks)


def associate(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], max_dist: float, s0: float, s2: float,
              min_cos: float = 0.7) -> Associations:
    """Projective association for ordered pairs (i -> j) at poses T (N,4,4) (T_ref_cam; None-free for used cams)."""
    out = {k: [] for k in ("i", "j", "p", "q", "n", "sigma")}
    N, H, W, _ = views.pts.shape
    dev = views.pts.device
    Tt = torch.as_tensor(np.asarray(T), dtype=torch.float32, device=dev)
    for i, j in pairs:
        src = views.samples[i]
        if not len(src):
            continue
        p = views.pts[i].reshape(-1, 3)[src]
        pn = views.normals[i].reshape(-1, 3)[src]
        Tji = torch.linalg.inv(Tt[j]) @ Tt[i]
        pj = p @ Tji[:3, :3].T + Tji[:3, 3]
        u, v, z = project(pj[None], views.K[j : j + 1])
        u, v, z = u[0], v[0], z[0]
        c, r = torch.round(u).long(), torch.round(v).long()
        inside = (z > 0.05) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        flat = (r.clamp(0, H - 1) * W + c.clamp(0, W - 1))
        ok = inside & views.valid[j].reshape(-1)[flat]
        q = views.pts[j].reshape(-1, 3)[flat]
        n = views.normals[j].reshape(-1, 3)[flat]
        d = pj - q
        nrm = pn @ Tji[:3, :3].T
        ok = ok & (d.norm(dim=-1) < max_dist) & ((nrm * n).sum(-1) > min_cos)
        if not ok.any():
            continue
        sig = torch.sqrt(depth_sigma(p[ok, 2], s0, s2) ** 2 + depth_sigma(q[ok, 2], s0, s2) ** 2)
        m = int(ok.sum())
        out["i"].append(np.full(m, i))
        out["j"].append(np.full(m, j))
        out["p"].append(p[ok].double().cpu().numpy())
        out["q"].append(q[ok].double().cpu().numpy())
        out["n"].append(n[ok].double().cpu().numpy())
        out["sigma"].append(sig.double().cpu().numpy())
    if not out["i"]:
        z3 = np.zeros((0, 3))
        return Associations(np.zeros(0, int), np.zeros(0, int), z3, z3, z3, np.zeros(0))
    return Associations(*(np.concatenate(out[k]) for k in ("i", "j", "p", "q", "n", "sigma")))


def consistency(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], inlier: float) -> np.ndarray:
    """Per ordered pair: fraction of source samples landing on valid target depth that agree within `inlier` metres.

    A camera that moved sees this drop with all its partners; its partners only with it (bump detection).
    Returns (len(pairs),) with NaN where too few samples land in the target view.
    """
    N, H, W, _ = views.pts.shape
    dev = views.pts.device
    Tt = torch.as_tensor(np.asarray(T), dtype=torch.float32, device=dev)
    res = np.full(len(pairs), np.nan)
    for k, (i, j) in enumerate(pairs):
        src = views.samples[i]
        if not len(src):
            continue
        p = views.pts[i].reshape(-1, 3)[src]
        Tji = torch.linalg.inv(Tt[j]) @ Tt[i]
        pj = p @ Tji[:3, :3].T + Tji[:3, 3]
        u, v, z = project(pj[None], views.K[j : j + 1])
        c, r = torch.round(u[0]).long(), torch.round(v[0]).long()
        inside = (z[0] > 0.05) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        flat = r.clamp(0, H - 1) * W + c.clamp(0, W - 1)
        ok = inside & views.valid[j].reshape(-1)[flat]
        if ok.sum() < 20:
            continue
        d = (pj - views.pts[j].reshape(-1, 3)[flat]).norm(dim=-1)
        res[k] = float(((d < inlier) & ok).sum()) / float(ok.sum())
    return res
