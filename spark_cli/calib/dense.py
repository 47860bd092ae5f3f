"""Dense depth consistency (the dense part of L_geo): projective association of sampled pixels between cameras.

A pixel p of camera i (back-projected with its depth) is moved into camera j with the current poses,
projected, and paired with j's back-projected point q and normal n at that pixel. The residual
n . (T_j^-1 T_i p - q) is point-to-plane; associations are re-made between solver rounds (like ICP),
so no feature is needed and the whole overlapping surface votes. All per-pixel work is torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from spark_cli.geometry.projection import backproject, pixel_grid, project


@dataclass
class DepthViews:
    """Per-camera smoothed points and validity of one frame (camera frames), flattened over cameras and pixels.

    Normals are not stored: they are taken at the pixels that are looked up (sources and associated targets,
    a few percent of all pixels), from the smoothed points `radius` pixels to either side.
    """

    pts: torch.Tensor  # (N*H*W,3) points read at valid pixels: the patch means (smoothed), or raw back-projections
    valid: torch.Tensor  # (N*H*W,) bool: depth, a full patch, no depth edge, and room for the normal's stencil
    K: torch.Tensor  # (N,3,3)
    shape: tuple[int, int, int]  # N, H, W
    radius: int  # normal stencil half-width, pixels
    samples: list[torch.Tensor]  # per camera, flat pixel indices (within the camera) sampled as sources
    patch: torch.Tensor  # (N*H*W,3) patch means everywhere: the normal's stencil (a neighbour may itself be invalid)
    sigma_scale: float = 1.0  # noise of the (smoothed) points relative to raw depth noise
    table: tuple | None = field(default=None, repr=False)  # cached source table (_sources)
    last: tuple | None = field(default=None, repr=False)  # the last projection (_project_pairs) and its poses
    known: tuple | None = field(default=None, repr=False)  # (normal per pixel, taken yet?) of the pixels normals() was asked

    def normals(self, flat: torch.Tensor) -> torch.Tensor:
        """Unit normals (M,3) facing the camera at global flat pixel indices (valid pixels only: the stencil
        of a valid pixel stays inside its own image). Each pixel's normal is taken once: the association asks for
        mostly the same target pixels every round."""
        if self.known is None:
            self.known = (torch.zeros((len(self.valid), 3), dtype=self.patch.dtype, device=flat.device),
                          torch.zeros(len(self.valid), dtype=torch.bool, device=flat.device))
        nrm, done = self.known
        new = flat[~done.index_select(0, flat)]
        if len(new):
            new = torch.unique(new)
            nrm[new], done[new] = self._normals(new), True
        return nrm.index_select(0, flat)

    def _normals(self, flat: torch.Tensor) -> torch.Tensor:
        return _stencil_normals(self.patch, flat, self.shape[2], self.radius)


def _stencil_normals(patch: torch.Tensor, flat: torch.Tensor, W: int, r: int) -> torch.Tensor:
    """Unit normals facing the camera at flat pixels, from the patch means r pixels to either side."""
    at = lambda f: patch.index_select(0, f)
    dx = at(flat + r) - at(flat - r)
    dy = at(flat + r * W) - at(flat - r * W)
    c = torch.cross(dx, dy, dim=-1)
    c = c / c.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return torch.where(((c * at(flat)).sum(-1) > 0)[:, None], -c, c)


def _planar(patch: torch.Tensor, valid: torch.Tensor, W: int, r: int, tol: torch.Tensor) -> tuple[torch.Tensor, tuple]:
    """(valid less the pixels whose patch means do not lie on a plane, DepthViews.known with the normals it took at
    every valid pixel, so they are not taken again). The test: the second differences of the patch means r
    pixels to either side, along the normal, summed over x and y, above `tol` (metres, per pixel). A patch mean
    lies on the surface only where it is planar; across an edge or a curve it sits off it by an amount that grows
    with the patch's size on the surface, which differs between cameras (distance, resolution), so the residuals
    between two cameras carry a bias the solve follows: refined from the truth, a 4-camera room ended 4.7 mm off
    (noise-free, one sensor) and 10-14 mm off (two sensors, or Kinect noise); without such patches 0.7-2.7 mm."""
    idx = torch.nonzero(valid).squeeze(1)
    at = lambda f: patch.index_select(0, f)
    n, c = _stencil_normals(patch, idx, W, r), at(idx)
    bend = ((n * (at(idx + r) + at(idx - r) - 2 * c)).sum(-1).abs() + (n * (at(idx + r * W) + at(idx - r * W) - 2 * c)).sum(-1).abs())
    out = valid.clone()
    out[idx[bend > tol.index_select(0, idx)]] = False
    nrm = torch.zeros((len(valid), 3), dtype=patch.dtype, device=patch.device)
    nrm[idx] = n
    return out, (nrm, valid.clone())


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


def _box(x: torch.Tensor, k: int, r: int, consume: bool = False) -> torch.Tensor:
    """k x k box mean from running sums (zero padding counts as zero; callers divide by the pooled mask).
    Two buffers in turn, in place where the sums allow (consume: x itself is the first; a fresh map of this size
    costs more in first-touch page faults than the arithmetic on it)."""
    A = x.cumsum_(-1) if consume else x.cumsum(-1)
    B = _window(A, r, -1)
    _window(B.cumsum_(-2), r, -2, out=A)
    return A.div_(k * k)


def _window(C: torch.Tensor, r: int, dim: int, out: torch.Tensor | None = None) -> torch.Tensor:
    """Sums over the 2r+1 entries centred on each index along `dim`, zero beyond the ends, from the running sums C
    along it: C[min(i + r, n - 1)] - C[i - r - 1] (0 before the start). The same bits as running sums over
    zero-padded input (cumsum accumulates in double: leading / trailing zeros change no sum), without the padded
    copy. Into `out` (not C itself) when given."""
    n = C.shape[dim]
    out = torch.empty_like(C) if out is None else out
    out.narrow(dim, 0, r + 1).copy_(C.narrow(dim, r, r + 1))
    torch.sub(C.narrow(dim, 2 * r + 1, n - 2 * r - 1), C.narrow(dim, 0, n - 2 * r - 1), out=out.narrow(dim, r + 1, n - 2 * r - 1))
    torch.sub(C.narrow(dim, n - 1, 1), C.narrow(dim, n - 2 * r - 1, r), out=out.narrow(dim, n - r, r))
    return out


def _smoothed(D: torch.Tensor, K: torch.Tensor, r: int, max_edge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(2r+1)^2 box mean of back-projected points (B,H,W,3) and where it is usable (B,H,W).

    Kinect noise at 3 m (~1.4 cm) swamps 1-pixel differences, so normals are taken over a patch; pixels on
    holes or depth edges (a jump > max_edge * z between adjacent pixels anywhere in the patch) get none.
    One running-sum pass over all channels (count, x, y, z, edge flag) in channel-first layout is all the
    per-pixel work on whole maps; normals are taken only at the looked-up pixels (DepthViews.normals).
    """
    k = 2 * r + 1
    B, H, W = D.shape
    valid_d = D > 0
    # Channels (count, x, y, z, edge flag) written in place into the one map the box sums then run on.
    X = torch.empty((B, 5, H, W), dtype=D.dtype, device=D.device)
    X[:, 0] = valid_d
    # Back-projection channel-first (zero depth gives a zero point, so the sums need no mask).
    u, v = pixel_grid(H, W, D.device, D.dtype)
    torch.mul((u - K[:, 0, 2].view(B, 1, 1)) / K[:, 0, 0].view(B, 1, 1), D, out=X[:, 1])
    torch.mul((v - K[:, 1, 2].view(B, 1, 1)) / K[:, 1, 1].view(B, 1, 1), D, out=X[:, 2])
    X[:, 3] = D
    # Depth edges: the largest jump between adjacent pixels, relative to depth (a slanted floor has many small
    # steps and passes; an occlusion boundary or a flying pixel has one big one).
    jump = torch.zeros_like(D)
    jx = (D[:, :, 1:] - D[:, :, :-1]).abs()
    jy = (D[:, 1:, :] - D[:, :-1, :]).abs()
    jump[:, :, 1:] = jx
    torch.maximum(jump[:, :, :-1], jx, out=jump[:, :, :-1])
    torch.maximum(jump[:, 1:], jy, out=jump[:, 1:])
    torch.maximum(jump[:, :-1], jy, out=jump[:, :-1])
    X[:, 4] = jump >= max_edge * D
    Bx = _box(X, k, r, consume=True)
    cnt = Bx[:, 0]
    ok = valid_d & (cnt > 0.9) & (Bx[:, 4] < 0.5 / (k * k))
    # Room for the normal's stencil (r pixels each way) inside the image. The stencil's patches themselves may
    # reach over a depth edge within 2r of it (tilted normals there; the association's normal-agreement test
    # and the robust loss take care of those): requiring them edge-free too removed so much of the overlap of
    # sparse rigs and real Kinect depth that the 4-camera ring failed and 7-Scenes ended 2.7 deg off.
    valid = torch.zeros_like(ok)
    valid[:, r:-r, r:-r] = ok[:, r:-r, r:-r]
    S = torch.empty((B, H, W, 3), dtype=D.dtype, device=D.device)
    torch.div(Bx[:, 1:4], cnt.clamp(min=1e-6)[:, None], out=S.permute(0, 3, 1, 2))  # straight into points-last layout
    return S, valid


def prepare(depths: list[np.ndarray], K: np.ndarray, samples: int, rng: np.random.Generator, max_edge: float = 0.05, device: str = "cpu",
            normal_radius: int = 3, smooth: bool = True, smooth_sigma: float = 0.3, planar: tuple[float, float, float] | None = None) -> DepthViews:
    """Back-project all cameras of one frame, smooth, and draw `samples` valid source pixels per camera.
    planar: (sigmas, s0, s2): only patches whose means lie on a plane within sigmas x the smoothed noise (_planar)."""
    D = torch.as_tensor(np.stack(depths), dtype=torch.float32, device=device)
    Kt = torch.as_tensor(K, dtype=torch.float32, device=device)
    S, valid = _smoothed(D, Kt, normal_radius, max_edge)
    # The patch mean of back-projected points lies on the surface wherever it is planar (a convex
    # combination of coplanar points) and carries 1/(2r+1) of the per-pixel noise: both ends of the
    # point-to-plane residual use it, and the normals are taken from it. Only valid pixels are ever read as
    # points (sources, associated targets); the stencil reads patch means.
    S = S.reshape(-1, 3)
    P = S if smooth else backproject(D, Kt).reshape(-1, 3)
    N, H, W = D.shape
    known = None
    if planar is not None and planar[0] > 0:
        k, s0, s2 = planar
        valid, known = _planar(S, valid.reshape(-1), W, normal_radius, k * smooth_sigma * depth_sigma(D.reshape(-1), s0, s2))
    picks = []
    vflat = valid.reshape(N, -1)
    for c in range(N):
        idx = torch.nonzero(vflat[c]).squeeze(1)
        if len(idx) > samples:
            sel = torch.as_tensor(rng.choice(len(idx), samples, replace=False), device=idx.device)
            idx = idx[sel]
        picks.append(idx)
    return DepthViews(P, valid.reshape(-1), Kt, (N, H, W), normal_radius, picks, S, smooth_sigma if smooth else 1.0, known=known)


def _sources(views: DepthViews):
    """(N,S) sampled pixel indices, their liveness, the samples' normals (N*S,3) and points coordinates first
    (3,N,S), built once per frame."""
    if views.table is None:
        N, H, W = views.shape
        dev = views.pts.device
        S = max(max(len(s) for s in views.samples), 1)
        idx = torch.zeros((N, S), dtype=torch.long, device=dev)
        live = torch.zeros((N, S), dtype=torch.bool, device=dev)
        for c, smp in enumerate(views.samples):
            if len(smp):
                idx[c, : len(smp)] = smp
                live[c, : len(smp)] = True
        flat = idx + (torch.arange(N, device=dev) * (H * W))[:, None]  # global indices: never copy images per pair
        nrm = torch.zeros((N, S, 3), device=dev)
        nrm[live] = views.normals(flat[live])
        views.table = (flat, live, nrm.reshape(N * S, 3), views.pts[flat].permute(2, 0, 1).contiguous())
    return views.table


def _project_pairs(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]]):
    """All pairs at once: source samples of i moved into j, their target pixel, and target validity.

    Returns (I, J, pj, R, dst, ok): I, J (P,), the sources in camera j coordinates first (3,P,S), the rotations
    R_ji (P,3,3), global target pixel indices (P,S) and whether the target is a valid pixel (P,S); S = samples per
    camera (cameras with fewer valid pixels repeat samples, masked out by `live`). The rotation is written out per coordinate plane: the same sums as a batched (S,3)x(3,3) matmul,
    which torch runs several times slower for an inner size of 3.
    """
    key = (np.asarray(T, dtype=np.float64).tobytes(), tuple(pairs))
    if views.last is not None and views.last[0] == key:  # the same poses again (bump check, then association)
        return views.last[1]
    N, H, W = views.shape
    dev = views.pts.device
    _, live, _, pts = _sources(views)
    I = torch.as_tensor([i for i, _ in pairs], device=dev)
    J = torch.as_tensor([j for _, j in pairs], device=dev)
    Tn = np.asarray(T, dtype=np.float64)
    Tji = np.linalg.inv(Tn[[j for _, j in pairs]]) @ Tn[[i for i, _ in pairs]]
    Tji = torch.as_tensor(Tji, dtype=torch.float32, device=dev)
    R, t = Tji[:, :3, :3], Tji[:, :3, 3]
    x, y, z = pts.index_select(1, I)
    Rc = R[:, :, :, None]
    pj = torch.stack([x * Rc[:, c, 0] + y * Rc[:, c, 1] + z * Rc[:, c, 2] + t[:, c, None] for c in range(3)])
    u, v, z = project(pj.permute(1, 2, 0), views.K[J])
    c, r = torch.round(u).long(), torch.round(v).long()
    inside = (z > 0.05) & (c >= 0) & (c < W) & (r >= 0) & (r < H) & live.index_select(0, I)
    dst = J[:, None] * (H * W) + r.clamp(0, H - 1) * W + c.clamp(0, W - 1)
    out = (I, J, pj, R, dst, inside & views.valid.index_select(0, dst.reshape(-1)).reshape(dst.shape))
    views.last = (key, out)
    return out


def associate(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], max_dist: float, s0: float, s2: float,
              min_cos: float = 0.7, gate_sigmas: float = 3.0) -> Associations:
    """Projective association for ordered pairs (i -> j) at poses T (N,4,4) (T_ref_cam).

    Returned in pair order (the solver's normal equations group residuals by camera pair). Candidates are carried
    as flat indices into the (P,S) pair x sample tables and every selection is one index_select (boolean masks on
    several tensors, and gathers of (M,3,3) rotations, cost more than the arithmetic)."""
    if not pairs or not any(len(s) for s in views.samples):
        z3 = np.zeros((0, 3))
        return Associations(np.zeros(0, int), np.zeros(0, int), z3, z3, z3, np.zeros(0))
    I, J, pj, R, dst, ok = _project_pairs(views, T, pairs)
    S = ok.shape[1]
    k = torch.nonzero(ok.reshape(-1)).squeeze(1)  # pair * S + sample
    pair = torch.div(k, S, rounding_mode="floor")
    smp = I.index_select(0, pair) * S + k - pair * S  # source camera * S + sample: rows of the (small) sample tables
    d = dst.reshape(-1).index_select(0, k)
    p, q = _sources(views)[3].reshape(3, -1).index_select(1, smp).T, views.pts.index_select(0, d)
    sig = views.sigma_scale * torch.sqrt(depth_sigma(p[:, 2], s0, s2) ** 2 + depth_sigma(q[:, 2], s0, s2) ** 2)
    # The gate never cuts into the noise (3 sigma): a gate narrower than the noise keeps only the samples
    # that happen to agree with the current poses and so anchors the solution where it started.
    gap = (pj.reshape(3, -1).index_select(1, k).T - q).contiguous()  # (the norm of a transposed layout is ~20x slower)
    keep = torch.nonzero(gap.norm(dim=-1) < torch.clamp(gate_sigmas * sig, min=max_dist)).squeeze(1)
    pair, smp, d, pqs = pair.index_select(0, keep), smp.index_select(0, keep), d.index_select(0, keep), torch.cat([p, q, sig[:, None]], 1).index_select(0, keep)
    n = views.normals(d)  # target normals only where a pair survived the gate
    ni = _sources(views)[2].index_select(0, smp)  # source normal, camera i
    Rk = R.reshape(-1, 9).index_select(0, pair)
    pn = torch.stack([ni[:, 0] * Rk[:, 3 * c] + ni[:, 1] * Rk[:, 3 * c + 1] + ni[:, 2] * Rk[:, 3 * c + 2] for c in range(3)], 1)  # in camera j
    keep = torch.nonzero((pn * n).sum(-1) > min_cos).squeeze(1)
    out = torch.cat([pqs, n], 1).index_select(0, keep).double().cpu().numpy()
    pair = pair.index_select(0, keep)
    return Associations(I.index_select(0, pair).cpu().numpy(), J.index_select(0, pair).cpu().numpy(), out[:, 0:3], out[:, 3:6], out[:, 7:10], out[:, 6])


def consistency(views: DepthViews, T: np.ndarray, pairs: list[tuple[int, int]], inlier: float) -> np.ndarray:
    """Per ordered pair: fraction of source samples landing on valid target depth that agree within `inlier` metres.

    A camera that moved sees this drop with all its partners; its partners only with it (bump detection).
    Returns (len(pairs),) with NaN where too few samples land in the target view.
    """
    if not pairs:
        return np.zeros(0)
    I, J, pj, R, dst, ok = _project_pairs(views, T, pairs)
    good = ok & ((pj.permute(1, 2, 0) - views.pts[dst]).norm(dim=-1) < inlier)
    cnt = ok.sum(1).double()
    frac = (good.sum(1).double() / cnt.clamp(min=1)).cpu().numpy()
    frac[(cnt < 20).cpu().numpy()] = np.nan
    return frac
