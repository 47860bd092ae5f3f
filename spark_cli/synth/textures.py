"""Procedural, feature-rich surface color as a function of the texture-space hit point (torch, vectorized).

Every camera that sees a surface point computes the same color for it, so keypoints match across views.
A smooth sinusoid gives too few SIFT matches between views 45 deg apart, and so does smooth fractal noise (~100
inliers here); what works is layered sharp-edged spots at five scales (2-33 cm): 300-860 RANSAC inliers per
neighbour pair of an 8-camera VGA ring (tests/test_synth_texture.py).
Objects with ids >= PLAIN get a plain albedo instead (smooth, low-contrast: painted walls; the random scene's
low-texture rooms, synth/random_scene.py). Shading is Lambertian from the face normal with a fixed light
direction: view-independent, like the albedo.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F

LIGHT = (0.35, 0.55, 0.76)  # direction towards the light (world, z up), normalized below
AMBIENT = 0.35
OCTAVES = (3.0, 6.0, 12.0, 24.0, 48.0)  # spot-layer frequencies, cycles per metre (33 cm .. 2 cm cells)
SPOT_THRESHOLD = 0.55  # a layer covers where its noise exceeds this (~40% of the surface)
SPOT_LEVELS = (0.08, 1.0, 0.3, 0.85, 0.05)  # brightness of each layer's spots (dark/bright alternate)
_MASK32 = 0xFFFFFFFF
PLAIN = 1 << 20  # object ids from here on are plain-painted (the other scenes' ids stay far below)
PLAIN_FREQS = (0.7, 2.0)  # cycles per metre of the plain albedo's two smooth shading layers
PLAIN_CONTRAST = (0.08, 0.04)  # their brightness amplitude (+-): a few grey levels, no edges


def _hash(ix: torch.Tensor, iy: torch.Tensor, iz: torch.Tensor, salt: torch.Tensor) -> torch.Tensor:
    """Integer lattice hash -> float in [0, 1) (int64 arithmetic, identical on every device)."""
    # Operands stay below 2**62: no signed overflow.
    h = (ix * 73856093 + iy * 19349663 + iz * 83492791 + (salt & 0x7FFFFFFF) * 0x27D4EB2D) & _MASK32
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & _MASK32
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & _MASK32
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).to(torch.float32) / float(1 << 24)


GRID = 96  # lattice cells per period of each octave's random grid (periods differ per octave: no visible repeat)


@functools.lru_cache(maxsize=16)
def _lattice(seed: int, octave: int) -> torch.Tensor:
    """Periodic random lattice (1,1,G+1,G+1,G+1) float32 in [0,1): the last layer repeats the first (wrap-around)."""
    i = torch.arange(GRID, dtype=torch.int64)
    g = _hash(i.view(-1, 1, 1), i.view(1, -1, 1), i.view(1, 1, -1), torch.tensor(seed * 977 + octave))
    g = torch.cat([g, g[:1]], 0)
    g = torch.cat([g, g[:, :1]], 1)
    g = torch.cat([g, g[:, :, :1]], 2)
    return g[None, None].contiguous()


def value_noise(p: torch.Tensor, seed: int, octave: int) -> torch.Tensor:
    """Value noise with smoothstep fade at points p (M,3) in lattice units, via one trilinear grid_sample.

    Trilinear interpolation at floor(p) + smoothstep(frac(p)) equals smoothstep-weighted value noise.
    """
    lat = _lattice(seed, octave).to(p.device)
    q = torch.remainder(p, GRID)
    f = torch.floor(q)
    w = q - f
    q = f + w * w * (3 - 2 * w)
    grid = (q / GRID * 2 - 1).view(1, 1, 1, -1, 3)  # grid_sample wants (x, y, z) -> (W, H, D) axes
    return F.grid_sample(lat, grid, mode="bilinear", align_corners=True).view(-1)


def _base_colors(obj: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two RGB colors per object id (primary, secondary), saturated enough to differ but not neon."""
    salt = obj * 7919 + seed * 104729
    cols = []
    for k in range(2):
        hue = _hash(obj, torch.full_like(obj, k), torch.zeros_like(obj), salt) * 2 * math.pi
        sat = 0.35 + 0.45 * _hash(obj, torch.full_like(obj, k + 2), torch.ones_like(obj), salt)
        val = 0.55 + 0.45 * _hash(obj, torch.full_like(obj, k + 4), torch.ones_like(obj), salt)
        rgb = torch.stack([torch.cos(hue), torch.cos(hue - 2.094), torch.cos(hue + 2.094)], -1) * 0.5 + 0.5
        cols.append(val[:, None] * ((1 - sat[:, None]) + sat[:, None] * rgb))
    return cols[0], cols[1]


def albedo(tex: torch.Tensor, obj: torch.Tensor, seed: int, footprint: torch.Tensor | None = None) -> torch.Tensor:
    """RGB albedo in [0,1] (M,3) at texture-space points tex (M,3) metres on objects obj (M,) int64.

    footprint: (M,) pixel size on the surface, metres. A layer whose cells span fewer than ~2 pixels fades out
    (like mip-mapping): one ray per pixel would otherwise alias it into view-dependent noise.

    A tinted background (2 cycles/m noise mixes the object's two colors) overpainted by layers of sharp-edged
    spots: layer k is where value noise at OCTAVES[k] cycles/m exceeds SPOT_THRESHOLD, painted with its own
    brightness. Sharp edges at five scales give SIFT many distinctive blobs and corners from 1.5 to 5 m.
    """
    tex = tex.to(torch.float32)
    plain = obj >= PLAIN
    if not bool(plain.any()):
        return _spots(tex, obj, seed, footprint)
    col = torch.empty((len(tex), 3), dtype=torch.float32)  # each point's noise is its own: paint the two kinds apart
    if not bool(plain.all()):
        keep = ~plain
        col[keep] = _spots(tex[keep], obj[keep], seed, None if footprint is None else footprint[keep])
    offs, c1, _ = _object_params(obj[plain], seed)
    col[plain] = _plain(tex[plain], offs, c1, seed).clamp(0, 1)
    return col


def _object_params(obj: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per point: its object's lattice offset (every object shows a different part of the noise field) and two colors."""
    uniq, inv = torch.unique(obj, return_inverse=True)
    offs = torch.stack([_hash(uniq, torch.full_like(uniq, k), torch.full_like(uniq, 7), torch.full_like(uniq, seed)) for k in range(3)], -1)
    c1, c2 = (c[inv] for c in _base_colors(uniq, seed))
    return (offs * GRID)[inv], c1, c2


def _spots(tex: torch.Tensor, obj: torch.Tensor, seed: int, footprint: torch.Tensor | None) -> torch.Tensor:
    offs, c1, c2 = _object_params(obj, seed)
    m = value_noise(tex * 2.0 + offs, seed, len(OCTAVES))[:, None]
    col = (c1 * m + c2 * (1 - m)) * 0.6
    for k, freq in enumerate(OCTAVES):
        spot = (value_noise(tex * freq + offs, seed, k) > SPOT_THRESHOLD)[:, None]
        level = SPOT_LEVELS[k % len(SPOT_LEVELS)]
        paint = (c1 if k % 2 else c2) * level + 0.1 * level
        if footprint is None:
            col = torch.where(spot, paint, col)
        else:
            alpha = (2.0 * (0.5 / freq) / footprint - 1.0).clamp(0, 1)[:, None]  # half a cycle: 0.5 px -> 0, 1 px -> 1
            col = torch.where(spot, col + alpha * (paint - col), col)
    return col.clamp(0, 1)


def _plain(tex: torch.Tensor, offs: torch.Tensor, c1: torch.Tensor, seed: int) -> torch.Tensor:
    """Paint: the object's color pulled towards light grey, modulated by +-12% of smooth noise (no sharp edges)."""
    base = 0.45 * c1 + 0.45
    shade = torch.ones_like(tex[:, :1])
    for k, (freq, amp) in enumerate(zip(PLAIN_FREQS, PLAIN_CONTRAST)):
        shade = shade + amp * (2 * value_noise(tex * freq + offs, seed, len(OCTAVES) + 1 + k)[:, None] - 1)
    return base * shade


def shade(normals: torch.Tensor) -> torch.Tensor:
    """Lambertian factor (M,) from face normals; |n.l| so a face's two sides and all views agree."""
    light = torch.tensor(LIGHT, dtype=normals.dtype, device=normals.device)
    light = light / light.norm()
    return AMBIENT + (1 - AMBIENT) * (normals @ light).abs()


def surface_color(tex: torch.Tensor, obj: torch.Tensor, normals: torch.Tensor, seed: int, footprint: torch.Tensor | None = None) -> torch.Tensor:
    """Shaded RGB uint8 (M,3)."""
    rgb = albedo(tex, obj, seed, footprint) * shade(normals.to(torch.float32))[:, None]
    return (rgb * 255 + 0.5).clamp(0, 255).to(torch.uint8)
