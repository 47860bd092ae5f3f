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
import torch.nn.functional as F

from spark_cli.geometry.projection import backproject, project


@dataclass
class DepthViews:
    """Per-camera back-projected points and normals of one frame (camera frames)."""

    pts: torch.Tensor  # (N,H,W,3)
    normals: torch.Tensor  # (N,H,W,3), zero where invalid
    valid: torch.Tensor  # (N,H,W) bool: depth and normal valid
    K: torch.Tensor  # (N,3,3)
    samples: list[torch.Tensor]  # per camera, flat pixel indices sampled as sources
    sigma_scale: float = 1.0  # noise of the (smoothed) points relative to raw depth noise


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


def resolve_device(name: str) -> str:
    """'auto' -> cuda when available, else cpu; 'cpu' / 'cuda' as given."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def depth_sigma(z: torch.Tensor, s0: float, s2: float) -> torch.Tensor:
    """Axial depth noise model sigma(z) = s0 + s2 (z - 0.4)^2 metres (Nguyen et al. 2012 for Kinect)."""
    return s0 + s2 * (z - 0.4).clamp(min=0) ** 2


def _box(x: torch.Tensor, k: int, r: int) -> torch.Tensor:
    """k x k box mean from running sums (zero padding counts as zero; callers divide by the pooled mask)."""
    c = F.pad(x, (r + 1, r, r + 1, r)).cumsum(-1)
    c = c[..., k:] - c[..., :-k]
    c = c.cumsum(-2)
    return (c[..., k:, :] - c[..., :-k, :]) / (k * k)


def _normals(D: torch.Tensor, P: torch.Tensor, r: int, max_edge: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normals (B,H,W,3) facing the camera, from a (2r+1)^2 box-smoothed point map, their validity, and that map.

    Kinect noise at 3 m (~1.4 cm) swamps 1-pixel differences, so the normal is taken over a patch; pixels on
    holes or depth edges (depth range in the patch > max_edge * z) get none.
    """
    k = 2 * r + 1
    m = (D > 0).float()[:, None]
    cnt = _box(m, k, r)
    S = _box(P.permute(0, 3, 1, 2) * m, k, r) / cnt.clamp(min=1e-6)
    # Depth edges: the largest jump between adjacent pixels anywhere in the patch, relative to depth (a slanted
    # floor has many small steps and passes; an occlusion boundary or a flying pixel has one big one).
    jump = torch.zeros_like(D)
    jx = (D[:, :, 1:] - D[:, :, :-1]).abs()
    jy = (D[:, 1:, :] - D[:, :-1, :]).abs()
    jump[:, :, 1:] = torch.maximum(jump[:, :, 1:], jx)
    jump[:, :, :-1] = torch.maximum(jump[:, :, :-1], jx)
    jump[:, 1:, :] = torch.maximum(jump[:, 1:, :], jy)
    jump[:, :-1, :] = torch.maximum(jump[:, :-1, :], jy)
    edge = _box((jump >= max_edge * D.clamp(min=1e-6)).float()[:, None], k, r)[:, 0]  # > 0: a big jump in the patch
    ok = (D > 0) & (cnt[:, 0] > 0.9) & (edge < 0.5 / (k * k))
    S = S.permute(0, 2, 3, 1)
    n = torch.zeros_like(P)
    dx = S[:, r:-r, 2 * r :] - S[:, r:-r, : -2 * r]
    dy = S[:, 2 * r :, r:-r] - S[:, : -2 * r, r:-r]
    c = torch.cross(dx, dy, dim=-1)
    c = c / c.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    c = torch.where(((c * P[:, r:-r, r:-r]).sum(-1) > 0)[..., None], -c, c)
    n[:, r:-r, r:-r] = c
    valid = torch.zeros_like(ok)
    valid[:, r:-r, r:-r] = ok[:, r:-r, r:-r]
    return torch.where(valid[..., None], n, torch.zeros_like(n)), valid, S


def prepare(depths: list[np.ndarray], K: np.ndarray, samples: int, rng: np.random.Generator, max_edge: float = 0.05, device: str = "cpu",
            normal_radius: int = 3, smooth: bool = True, smooth_sigma: float = 0.3) -> DepthViews:
    """Back-project all cameras of one frame, estimate normals, and draw `samples` valid source pixels per camera."""
    D = torch.as_tensor(np.stack(depths), dtype=torch.float32, device=device)
    Kt = torch.as_tensor(K, dtype=torch.float32, device=device)
    P = backproject(D, Kt)
    normals, valid, S = _normals(D, P, normal_radius, max_edge)
    if smooth:
        # The patch mean of back-projected points lies on the surface wherever it is planar (a convex
        # combination of coplanar points) and carries 1/(2r+1) of the per-pixel noise: both ends of the
        # point-to-plane residual use it (edges are already excluded by the validity test).
        P = torch.where(valid[..., None], S, P)
    picks = []
    for c in range(len(depths)):
        idx = torch.nonzero(valid[c].reshape(-1)).squeeze(1)
        if len(idx) > samples:
            sel = torch.as_tensor(rng.choice(len(idx), samples, replace=False), device=idx.device)
            idx = idx[sel]
        picks.append(idx)
    return DepthViews(P, normals, valid, Kt, picks, smooth_sigma if smooth else 1.0)


def _project_pairs(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]]):
    """All pairs at once: source samples of i moved into j, their target pixel, and target validity.

    Returns (I, J, p, pn_in_j, pj, flat_target, ok) with shapes (P,S) / (P,S,3), S = samples per camera
    (cameras with fewer valid pixels repeat samples, masked out by `live`).
    """
    N, H, W, _ = views.pts.shape
    dev = views.pts.device
    S = max(len(s) for s in views.samples)
    idx = torch.zeros((N, S), dtype=torch.long, device=dev)
    live = torch.zeros((N, S), dtype=torch.bool, device=dev)
    for c, smp in enumerate(views.samples):
        if len(smp):
            idx[c, : len(smp)] = smp
            live[c, : len(smp)] = True
    I = torch.as_tensor([i for i, _ in pairs], device=dev)
    J = torch.as_tensor([j for _, j in pairs], device=dev)
    Tn = np.asarray(T, dtype=np.float64)
    Tji = np.linalg.inv(Tn[[j for _, j in pairs]]) @ Tn[[i for i, _ in pairs]]
    Tji = torch.as_tensor(Tji, dtype=torch.float32, device=dev)
    HW = H * W
    all_pts = views.pts.reshape(-1, 3)
    all_nrm = views.normals.reshape(-1, 3)
    src = I[:, None] * HW + idx[I]  # global flat indices: never copy whole images per pair
    p, pn = all_pts[src], all_nrm[src]
    R, t = Tji[:, :3, :3], Tji[:, :3, 3]
    pj = p @ R.transpose(1, 2) + t[:, None]
    pnj = pn @ R.transpose(1, 2)
    u, v, z = project(pj, views.K[J])
    c, r = torch.round(u).long(), torch.round(v).long()
    inside = (z > 0.05) & (c >= 0) & (c < W) & (r >= 0) & (r < H) & live[I]
    flat = r.clamp(0, H - 1) * W + c.clamp(0, W - 1)
    dst = J[:, None] * HW + flat
    ok = inside & views.valid.reshape(-1)[dst]
    q, n = all_pts[dst], all_nrm[dst]
    return I, J, p, pnj, pj, q, n, ok


def associate(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], max_dist: float, s0: float, s2: float,
              min_cos: float = 0.7, gate_sigmas: float = 3.0) -> Associations:
    """Projective association for ordered pairs (i -> j) at poses T (N,4,4) (T_ref_cam)."""
    if not pairs or not any(len(s) for s in views.samples):
        z3 = np.zeros((0, 3))
        return Associations(np.zeros(0, int), np.zeros(0, int), z3, z3, z3, np.zeros(0))
    I, J, p, pnj, pj, q, n, ok = _project_pairs(views, T, pairs)
    sig_all = views.sigma_scale * torch.sqrt(depth_sigma(p[..., 2], s0, s2) ** 2 + depth_sigma(q[..., 2], s0, s2) ** 2)
    # The gate never cuts into the noise (3 sigma): a gate narrower than the noise keeps only the samples
    # that happen to agree with the current poses and so anchors the solution where it started.
    gate = torch.clamp(gate_sigmas * sig_all, min=max_dist)
    ok = ok & ((pj - q).norm(dim=-1) < gate) & ((pnj * n).sum(-1) > min_cos)
    sel = torch.nonzero(ok)
    a, b = sel[:, 0], sel[:, 1]
    pp, qq = p[a, b], q[a, b]
    sig = sig_all[a, b]
    f = lambda x: x.double().cpu().numpy()
    return Associations(I[a].cpu().numpy(), J[a].cpu().numpy(), f(pp), f(qq), f(n[a, b]), f(sig))


def consistency(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], inlier: float) -> np.ndarray:
    """Per ordered pair: fraction of source samples landing on valid target depth that agree within `inlier` metres.

    A camera that moved sees this drop with all its partners; its partners only with it (bump detection).
    Returns (len(pairs),) with NaN where too few samples land in the target view.
    """
    if not pairs:
        return np.zeros(0)
    I, J, p, pnj, pj, q, n, ok = _project_pairs(views, T, pairs)
    good = ok & ((pj - q).norm(dim=-1) < inlier)
    cnt = ok.sum(1).double()
    frac = (good.sum(1).double() / cnt.clamp(min=1)).cpu().numpy()
    frac[(cnt < 20).cpu().numpy()] = np.nan
    return frac
