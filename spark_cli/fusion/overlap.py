"""The camera neighbour graph: which cameras see the same surfaces, and where (tiles), for one frame.

Tile centres are mapped into other cameras with the pairs' pixel-to-pixel transforms (pair_transforms) and
tested against their depth (frustum + depth agreement, visibility.classify). O[i, j] is the fraction of i's valid samples that j sees too, estimated
for every pair from every s-th tile row and column (~100 samples per camera; VGA: s = 3, 1/9 of the tiles):
the only N^2 part of a frame.
Each camera keeps its k best partners (O >= min_overlap); the graph is then made symmetric (i-j is an edge if
either picked the other) because ownership of a fused point must be decided by both sides of a pair (see
fuseflow.py). Only the graph's pairs then test every tile centre.

The tiles of i whose centre sample agreed with j (or saw free space in j) are associated with j, and the tiles
next to them where one of 4 further samples does (the overlap's border): pixels far from any co-visible sample
are skipped.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from spark_cli.fusion.visibility import classify, pair_project, project_pixels, tile_index, word_tolerance


def all_pairs(N: int, device=None) -> torch.Tensor:
    """Every directed pair [i, j], i != j, (N*(N-1), 2)."""
    return (~torch.eye(N, dtype=torch.bool, device=device)).nonzero()


def pair_transforms(Tw: torch.Tensor, K: torch.Tensor, Kinv: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """(P, 24) per directed pair [i, j]: A (9, row-major) and b (3) with K_j [R|t]_j<-i (d K_i^-1 [u v 1]) =
    d A [u v 1] + b, i.e. source pixel (u, v) at depth d -> pixel-homogeneous coordinates in j (pair_project); c (3)
    = j's centre and B (9, row-major) = R_j K_j^-1 in the world frame: j's pixel (u, v) at depth d is d B [u v 1] + c."""
    Ri, ti = Tw[pairs[:, 0], :3, :3], Tw[pairs[:, 0], :3, 3]
    Rj, tj = Tw[pairs[:, 1], :3, :3], Tw[pairs[:, 1], :3, 3]
    M = K[pairs[:, 1]] @ Rj.transpose(1, 2)
    A = M @ Ri @ Kinv[pairs[:, 0]]
    b = (M @ (ti - tj)[:, :, None])[:, :, 0]
    return torch.cat([A.reshape(-1, 9), b, tj, (Rj @ Kinv[pairs[:, 1]]).reshape(-1, 9)], 1)


def pair_covisibility(depth_s, uv_s, pt, tab, sizes, tile: int, tiles_x: int, pairs: torch.Tensor, seen=None):
    """Per-sample co-visibility of directed camera pairs [i, j] (P,2): do i's samples agree with j's depth, or
    does j see free space through them.

    depth_s (N,S) gated depth at the samples, uv_s (2,S) their pixel (u, v) (the same in every camera), pt (P, >=12)
    the pairs' pair_transforms, tab: the planar tile-major tables (N * pixels per camera,) of gated depth and the word
    holding the tolerance (visibility.table_words), then others, sizes (N,2) [width, height]; seen: seen_by or its
    compiled kernel. Returns agree, free (P, S) bool.
    """
    if not len(pairs):
        empty = torch.zeros((0, depth_s.shape[1]), dtype=torch.bool, device=depth_s.device)
        return empty, empty
    a, f = (seen or seen_by)(depth_s[pairs[:, 0]].T.contiguous(), uv_s[0][:, None], uv_s[1][:, None], pt[:, :12].T.contiguous(), pairs[:, 1], tab, sizes, tile, tiles_x)
    return (a > 0).T.contiguous(), (f > 0).T.contiguous()


def seen_by(d, u, v, pt, j, tab, sizes, tile: int, tiles_x: int):
    """agree, free (S,E) 1.0 / 0.0 of source pixels (u, v) (broadcastable to d) at depths d (S,E) (0 = none) in
    cameras j (E,), through the pair transforms pt (>=12, E) (transposed: one column per pair, so that the pairs are
    the vectorized dimension even with few samples each; elementwise: no batched 3x3 products of tiny matrices).
    Float, not bool: inductor stores bool tensors slower (these kernels 5.0 -> 3.0 ms per 8 x VGA frame)."""
    x, y, z = pair_project(d, u, v, pt)
    u, v, ok = project_pixels(x, y, z, sizes[j, 0], sizes[j, 1], d > 0)
    idx = tile_index(u, v, ok, tile, tiles_x) + j * (len(tab[0]) // len(sizes))
    _, agree, free = classify(z, tab[0][idx], word_tolerance(tab[1][idx]), ok)
    return torch.where(agree, 1.0, 0.0), torch.where(free, 1.0, 0.0)


def pair_tiles(covis, pairs, pt, depth_q, uv_q, tab, sizes, tile: int, tiles_x: int, seen=None) -> torch.Tensor:
    """(P, tiles) bool: the tiles of i to associate with j. covis (P, ty, tx): the tile-centre samples that agree
    with j or see free space in j. A tile next to such a tile (the overlap's border, where the centre may miss it)
    is also associated if one of its 4 further samples (depth_q (N, tiles, 4), pixels uv_q (2, tiles, 4)) is."""
    P, ty, tx = covis.shape
    ring = (F.max_pool2d(covis.view(P, 1, ty, tx).to(torch.float32), 3, 1, 1)[:, 0] > 0) & ~covis
    covis = covis.reshape(P, ty * tx).clone()
    e, tl = ring.reshape(P, ty * tx).nonzero(as_tuple=True)
    if len(e):
        T = lambda x: x.T.contiguous()  # noqa: E731 - (rows, 4) -> (4, rows): seen_by's layout
        a, f = (seen or seen_by)(T(depth_q[pairs[e, 0], tl]), T(uv_q[0, tl]), T(uv_q[1, tl]), T(pt[e, :12]), pairs[e, 1], tab, sizes, tile, tiles_x)
        covis[e, tl] = (a + f).amax(0) > 0
    return covis


def overlap_matrix(agree: torch.Tensor, pairs: torch.Tensor, depth_s: torch.Tensor) -> torch.Tensor:
    """O (N,N): O[i,j] = fraction of i's valid samples that agree with j's depth (agree (P,S) of `pairs`)."""
    N = depth_s.shape[0]
    n = (depth_s > 0).sum(1).clamp(min=1).to(torch.float32)
    O = torch.zeros((N, N), device=depth_s.device)
    O[pairs[:, 0], pairs[:, 1]] = agree.sum(1).to(torch.float32) / n[pairs[:, 0]]
    return O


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
