"""The camera neighbour graph: which cameras see the same surfaces, and where (tiles), for one frame.

One sample per image tile (its centre pixel) is back-projected with the camera's extrinsics and tested against
every other camera's depth (frustum + depth agreement, visibility.classify). O[i, j] is the fraction of i's valid
samples that j sees too. Each camera keeps its k best partners (O >= min_overlap); the graph is then made
symmetric (i-j is an edge if either picked the other) because ownership of a fused point must be decided by
both sides of a pair (see fuseflow.py). The sample test costs N^2 * tiles - about 1/256 of the per-pixel work for
16 px tiles - so fusion stays linear in cameras in practice.

The tiles of i whose sample agreed with j (or saw free space in j), dilated by one tile, are the only tiles of
i that are associated with j: pixels far from any co-visible sample are skipped.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from spark_cli.fusion.visibility import classify, project_pixels, tile_index


def sample_covisibility(depth_s, rays_s, K, T, tab, sizes, tile: int, tiles_x: int):
    """Per-sample co-visibility of every camera pair.

    depth_s (N,S) gated depth at the samples, rays_s (N,3,S) camera rays (z = 1), K (N,3,3), T (N,4,4) T_world_cam,
    tab (>=2, N*S*tile*tile): the planar tile-major tables of gated depth and tolerance, sizes (N,2) [width, height].
    Returns agree, free (N_i, N_j, S) bool; the diagonal is False.
    """
    N, S = depth_s.shape
    Pc = rays_s * depth_s[:, None]  # (N,3,S) camera frame
    R, t = T[:, :3, :3], T[:, :3, 3]
    Pw = R @ Pc + t[:, :, None]  # (N,3,S) world
    # Into every camera j: X_j = K_j R_j^T (p - t_j), all samples of all cameras at once.
    Pall = Pw.permute(1, 0, 2).reshape(1, 3, N * S)
    M = K @ R.transpose(1, 2)  # (N,3,3)
    X = M @ (Pall - t[:, :, None])  # (Nj,3,N*S)
    src_ok = (depth_s > 0).reshape(1, N * S)
    z = X[:, 2]
    u, v, ok = project_pixels(X[:, 0], X[:, 1], z, sizes[:, 0:1], sizes[:, 1:2], src_ok)
    idx = tile_index(u, v, ok, tile, tiles_x) + torch.arange(N, device=X.device)[:, None] * (S * tile * tile)
    _, agree, free = classify(z, tab[0][idx], tab[1][idx], ok)
    eye = torch.eye(N, dtype=torch.bool, device=X.device)
    agree = agree.view(N, N, S).transpose(0, 1) & ~eye[:, :, None]
    free = free.view(N, N, S).transpose(0, 1) & ~eye[:, :, None]
    return agree, free


def overlap_matrix(agree: torch.Tensor, depth_s: torch.Tensor) -> torch.Tensor:
    """O[i,j] = fraction of i's valid samples that agree with j's depth."""
    n = (depth_s > 0).sum(1).clamp(min=1).to(torch.float32)
    return agree.sum(2).to(torch.float32) / n[:, None]


def neighbor_pairs(O: torch.Tensor, k: int, min_overlap: float) -> torch.Tensor:
    """Directed pairs (P,2) [i, j] of the symmetric k-nearest-overlap graph."""
    N = O.shape[0]
    if N < 2 or k <= 0:
        return torch.zeros((0, 2), dtype=torch.int64, device=O.device)
    k = min(k, N - 1)
    vals, idx = O.topk(k, dim=1)
    pick = torch.zeros((N, N), dtype=torch.bool, device=O.device)
    pick.scatter_(1, idx, vals >= min_overlap)
    pick &= O >= min_overlap
    pick |= pick.T.clone()
    return pick.nonzero()


def pair_tiles(agree, free, pairs: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(P, ty, tx) bool: tiles of i to associate with j (co-visible sample, dilated by one tile)."""
    ty, tx = grid
    m = (agree | free)[pairs[:, 0], pairs[:, 1]].view(-1, 1, ty, tx).to(torch.float32)
    return F.max_pool2d(m, 3, 1, 1)[:, 0] > 0
