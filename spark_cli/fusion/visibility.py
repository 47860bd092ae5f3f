"""Visibility V_j of a 3D point in camera j (Eq. 11-12) and the depth test that associates observations.

A point p with depth z in camera j, projected to pixel u_j (nearest pixel), is compared with the depth d = D_j(u_j)
that camera j measured there, with a tolerance tol that grows with depth (sensor noise ~ z^2) and with the local
slope of j's depth (the nearest-pixel lookup is off by up to ~0.7 px):

    outside j's image, behind j, or d = 0   -> j knows nothing:         V_j = 0
    z > d + tol                              -> hidden behind j's surface: V_j = 0   (occluded, Eq. 12)
    |z - d| <= tol                           -> j sees the same surface:  V_j = 1, an agreeing observation
    z < d - tol                              -> p floats in free space that j looks through: evidence against p
"""

from __future__ import annotations

import torch

from spark_cli.config import FuseConfig
from spark_cli.fusion.confidence import sigma_z


def tolerance(sigma: torch.Tensor, slope: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Per-pixel association tolerance (m) of a target camera: assoc_min + k sigma + assoc_slope * slope, where sigma
    is the standard error of the target's depth (D^r: sigma_z / (2r + 1) where a window is averaged, sigma_z(d) for
    a raw reading)."""
    return cfg.assoc_min + cfg.assoc_sigmas * sigma + cfg.assoc_slope * slope


UNIT = 1e-4  # metres: the steps of tolerance and standard error in the packed table (0.1 mm)


def pack_tolerance(tol: torch.Tensor, se: torch.Tensor) -> torch.Tensor:
    """Association tolerance and the standard error of the depth in one float, exact in float32 (< 2^24):
    ceil(tol / UNIT) * 256 + min(255, floor(se / UNIT)) (tolerance up to 6.5 m, standard error up to 2.55 cm)."""
    return torch.ceil(tol * (1.0 / UNIT)).clamp(max=65535.0) * 256.0 + torch.floor(se * (1.0 / UNIT)).clamp(max=255.0)


def table_words(packed: torch.Tensor, conf_q: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two int32 words per pixel that the association looks up besides the depth, from pack_tolerance's `packed`,
    the key's quantized confidence conf_q (0..2^15-1, float) and the colour rgb (int32, r + 256 g + 65536 b):
    w1 = conf_q * 2^16 + tolerance steps, w2 = standard-error steps (a byte, stored signed: no int32 overflow) * 2^24
    + rgb. Three tables instead of four: a look-up reads 12 bytes, not 16 (the tables do not fit the cache)."""
    hi = torch.floor(packed * (1.0 / 256.0))
    se = (packed - hi * 256.0).to(torch.int32)
    return conf_q.to(torch.int32) * 65536 + hi.to(torch.int32), ((se ^ 128) - 128) * 16777216 + rgb


def word_tolerance(w1: torch.Tensor) -> torch.Tensor:
    """Association tolerance in metres from table_words' w1 (ceil to UNIT, as pack_tolerance)."""
    return (w1 & 65535).to(torch.float32) * UNIT


def word_inverse_variance(w2: torch.Tensor) -> torch.Tensor:
    """Inverse variance 1 / se^2 of the depth in 1 / cm^2 from table_words' w2 (se taken at the middle of its 0.1 mm
    step)."""
    se = (((w2 >> 24) & 255).to(torch.float32) + 0.5) * (UNIT * 100.0)
    return 1.0 / (se * se)


def project_pixels(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, width, height, src_ok: torch.Tensor | None = None):
    """Image-homogeneous coordinates (x, y, z) = K_j [R|t] p, each (..., P)  ->  nearest pixel u, v (float, integral
    values) and the in-view mask. `width`/`height` may be tensors broadcastable to (..., 1). The components come
    separately so that a compiled caller never materializes a stacked (..., 3, P) tensor."""
    inv = 1.0 / z
    u = torch.floor(x * inv + 0.5)
    v = torch.floor(y * inv + 0.5)
    ok = (z > 1e-6) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
    if src_ok is not None:
        ok = ok & src_ok
    return u, v, ok


def pair_project(d: torch.Tensor, u, v, coef):
    """Pixel-homogeneous (x, y, z) in the target camera of source pixels (u, v) at depth d: d A [u v 1] + b, with
    A (9, row-major) and b (3) the first 12 entries of coef (overlap.pair_transforms), each broadcastable to d:
    e.g. (12, r, 1) columns of one row per leading index of d, or (12, E) for d (S, E). Separate components (see
    project_pixels)."""
    return tuple(d * (coef[3 * c] * u + coef[3 * c + 1] * v + coef[3 * c + 2]) + coef[9 + c] for c in range(3))


def tile_index(u: torch.Tensor, v: torch.Tensor, ok: torch.Tensor, tile: int, tiles_x: int, dtype=torch.int64) -> torch.Tensor:
    """Flat index (int64, or `dtype`) of pixel (u, v) in one camera's tile-major map (tile rows of tile*tile pixels, tiles_x
    tiles per image row); 0 where not ok (callers mask what they read). Float arithmetic on purpose: exact for
    maps below 2^24 pixels, and vectorized, where int64 division is not (3x slower association). int32 where the
    caller's tables have < 2^31 entries: half the vector width of int64 for the index arithmetic and wrap checks
    of the compiled look-ups (association 46.6 -> 42.4 ms per 8 x VGA frame)."""
    tu = torch.floor(u * (1.0 / tile))
    tv = torch.floor(v * (1.0 / tile))
    loc = (tv * tiles_x + tu) * (tile * tile) + (v - tv * tile) * tile + (u - tu * tile)
    return torch.where(ok, loc, 0.0).to(dtype)


def pixel_lookup(X: torch.Tensor, width, height):
    """(row-major pixel index v * width + u (..., P) int64, depth z, in-view mask) of image-homogeneous points X."""
    z = X[..., 2, :]
    u, v, ok = project_pixels(X[..., 0, :], X[..., 1, :], z, width, height)
    idx = torch.where(ok, v * width + u, 0.0).to(torch.int64)
    return idx, z, ok


def classify(z: torch.Tensor, d: torch.Tensor, tol: torch.Tensor, in_view: torch.Tensor):
    """(visible, agree, free) masks for point depths z against measured depths d (0 = none)."""
    has = in_view & (d > 0)
    diff = z - d
    agree = has & (diff.abs() <= tol)
    free = has & (diff < -tol)
    visible = has & (diff <= tol)
    return visible, agree, free


def visibility(points: torch.Tensor, T_world_cam: torch.Tensor, K: torch.Tensor, depth: torch.Tensor, cfg: FuseConfig, slope: torch.Tensor | None = None):
    """V_j (M,) bool and free-space mask (M,) of world points (M,3) in one camera with depth map (H,W)."""
    H, W = depth.shape
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    pc = (points - t) @ R  # world -> camera j
    X = (pc @ K.T).T  # (3, M)
    idx, z, ok = pixel_lookup(X, W, H)
    d = depth.reshape(-1)[idx]
    s = torch.zeros_like(d) if slope is None else slope.reshape(-1)[idx]
    visible, _, free = classify(z, d, tolerance(sigma_z(d, cfg), s, cfg), ok)
    return visible, free
