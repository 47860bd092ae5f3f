"""Depth-sensor noise models (torch; numpy in -> numpy out). Depth in metres, 0 = no measurement.

none       exact depth.
kinect     Kinect v1 (structured light), Nguyen et al. 2012: axial sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m;
           disparity quantization in 1/8 px steps of the native sensor (f = 580 px, baseline 7.5 cm), i.e. a depth
           step q(z) = z^2 / (f B) / 8; the Gaussian part is reduced to sqrt(sigma_z^2 - q^2/12) so that the total
           std after quantization still equals sigma_z (Sheppard's correction; exact to <1% because the Gaussian
           is always wider than q/2); lateral noise (edges move by a pixel in ~half the places, ~0.8 px std) and flying pixels at depth edges; dropouts at
           grazing incidence (rising linearly from 72 to 88 deg) and outside 0.4-5 m.
realsense  active stereo (D4xx-like): RMS sigma_z(z) = z^2 s / (f B), s = 0.08 px subpixel error, B = 50 mm,
           f = the image's fx in px; no extra quantization (sub-pixel disparity is fine-grained); the same
           edge and dropout effects, range 0.3-6 m.

Flying pixels: at a depth discontinuity (4-neighbours differ by > 5 cm + 3% z) a pixel takes, with probability
`flying`, a depth interpolated between the local foreground and background - a point floating in free space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spark_cli.errors import SparkError

MODELS = ("none", "kinect", "realsense")

KINECT_FOCAL_PX = 580.0  # native IR camera focal length (640x480), px
KINECT_BASELINE_M = 0.075  # projector-camera baseline, m
KINECT_SUBPIXEL = 1.0 / 8.0  # disparity resolution, px
REALSENSE_SUBPIXEL = 0.08  # RMS subpixel disparity error s, px
REALSENSE_BASELINE_M = 0.050  # stereo baseline B, m
EDGE_ABS_M, EDGE_REL = 0.05, 0.03  # neighbours differing by more than EDGE_ABS + EDGE_REL * z: a depth edge


@dataclass(frozen=True)
class Range:
    near: float  # m
    far: float  # m
    graze_start_deg: float  # incidence angle where dropouts begin
    graze_end_deg: float  # ... and where every pixel drops


RANGES = {"kinect": Range(0.4, 5.0, 72.0, 88.0), "realsense": Range(0.3, 6.0, 72.0, 88.0)}


def kinect_sigma_z(z):
    """Axial std (m) of Kinect v1 depth at distance z (m), Nguyen et al. 2012 (frontal surface)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def kinect_quant_step(z):
    """Depth step (m) of 1/8-px disparity quantization at depth z (m)."""
    return z**2 / (KINECT_FOCAL_PX * KINECT_BASELINE_M) * KINECT_SUBPIXEL


def realsense_sigma_z(z, fx: float):
    """RMS depth error (m) of active stereo at depth z (m) for focal length fx (px): z^2 s / (f B)."""
    return z**2 * REALSENSE_SUBPIXEL / (fx * REALSENSE_BASELINE_M)


def sigma_z(z, model: str, fx: float = 525.0):
    """Total axial std (m) of `model` at depth z - what a flat frontal wall shows."""
    if model == "kinect":
        return kinect_sigma_z(z)
    if model == "realsense":
        return realsense_sigma_z(z, fx)
    if model == "none":
        return 0.0 * z
    raise SparkError(f"unknown noise model {model!r} (choose {', '.join(MODELS)})", "--noise")


def _generator(rng, device) -> torch.Generator:
    if isinstance(rng, torch.Generator):
        return rng
    if isinstance(rng, np.random.Generator):
        seed = int(rng.integers(0, 2**62))
    else:
        seed = int(rng)
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g


def _edge_effects(z: torch.Tensor, gen: torch.Generator, flying: float) -> torch.Tensor:
    """Lateral jitter and flying pixels at depth discontinuities. z (B,H,W), 0 = invalid.

    A jump is a pair of 4-neighbours whose depths differ by more than EDGE_ABS + EDGE_REL * z. Only jump pixels
    draw random numbers (sparse), which keeps this cheap on full frames.
    """
    B, H, W = z.shape
    out = z.clone()
    for axis in (2, 1):  # horizontal, then vertical neighbours
        n = z.shape[axis] - 1
        a, b = z.narrow(axis, 0, n), z.narrow(axis, 1, n)
        jump = (a - b).abs() > EDGE_ABS_M + EDGE_REL * torch.minimum(a, b)
        ib, ir, ic = jump.nonzero(as_tuple=True)
        jr, jc = (ir, ic + 1) if axis == 2 else (ir + 1, ic)
        za, zb = z[ib, ir, ic], z[ib, jr, jc]
        ok = (za > 0) & (zb > 0)
        ib, ir, ic, jr, jc, za, zb = (x[ok] for x in (ib, ir, ic, jr, jc, za, zb))
        if len(ib) == 0:
            continue
        u = torch.rand((4, len(ib)), generator=gen, device=z.device)
        # Lateral noise (~0.8 px std, Nguyen et al.): in about half the pairs the edge moves by one pixel.
        first = u[1] < 0.5  # which pixel of the pair is affected
        tb_r, tb_c = torch.where(first, ir, jr), torch.where(first, ic, jc)
        src = torch.where(first, zb, za)
        lat = u[0] < 0.53
        out[ib[lat], tb_r[lat], tb_c[lat]] = src[lat]
        # Flying pixels: mixed foreground/background returns, floating between the two surfaces.
        fly = u[2] < flying
        mix = torch.minimum(za, zb) + (0.15 + 0.7 * u[3]) * (za - zb).abs()
        out[ib[fly], tb_r[fly], tb_c[fly]] = mix[fly]
    return out


def apply_noise(depth_m, model: str, rng, cos_incidence=None, K=None, flying: float = 0.3):
    """Noisy depth from exact depth (H,W) or (B,H,W) metres, 0 = no hit.

    rng: torch.Generator, numpy Generator or int seed. cos_incidence: |cos| of the angle between the viewing ray
    and the surface normal, same shape (None = frontal). K: (3,3) or (B,3,3) intrinsics (realsense needs fx;
    default 525 px). flying: probability that a depth-edge pixel becomes a flying pixel.
    """
    if model not in MODELS:
        raise SparkError(f"unknown noise model {model!r} (choose {', '.join(MODELS)})", "--noise")
    as_numpy = isinstance(depth_m, np.ndarray)
    z = torch.as_tensor(depth_m).to(torch.float32)
    squeeze = z.ndim == 2
    if squeeze:
        z = z[None]
    if model == "none":
        out = z.clone()
    else:
        gen = _generator(rng, z.device)
        B = z.shape[0]
        valid = z > 0
        z = _edge_effects(z, gen, flying)
        if model == "kinect":
            q = kinect_quant_step(z)
            sig = torch.sqrt(torch.clamp(kinect_sigma_z(z) ** 2 - q**2 / 12, min=0) + 1e-12)
            sig = torch.maximum(sig, 0.3 * kinect_sigma_z(z))
            zn = z + torch.randn(z.shape, generator=gen, device=z.device) * sig
            fb = KINECT_FOCAL_PX * KINECT_BASELINE_M
            disp = torch.round(fb / zn.clamp(min=0.05) / KINECT_SUBPIXEL) * KINECT_SUBPIXEL
            zn = fb / disp.clamp(min=KINECT_SUBPIXEL)
        else:
            if K is None:
                fx = torch.full((B, 1, 1), 525.0, device=z.device)
            else:
                Kt = torch.as_tensor(K, dtype=torch.float32, device=z.device).reshape(-1, 3, 3)
                fx = Kt[:, 0, 0].expand(B).reshape(B, 1, 1) if Kt.shape[0] == 1 else Kt[:, 0, 0].reshape(B, 1, 1)
            zn = z + torch.randn(z.shape, generator=gen, device=z.device) * realsense_sigma_z(z, fx)
        rg = RANGES[model]
        keep = valid & (z > 0) & (zn >= rg.near) & (zn <= rg.far)
        if cos_incidence is not None:
            c = torch.as_tensor(cos_incidence, dtype=torch.float32, device=z.device).reshape(z.shape).abs().clamp(0, 1)
            # Dropout probability rises linearly from graze_start to graze_end (angle from the normal).
            c0, c1 = np.cos(np.radians(rg.graze_start_deg)), np.cos(np.radians(rg.graze_end_deg))
            gb, gr, gc = (keep & (c < c0)).nonzero(as_tuple=True)
            ang = torch.rad2deg(torch.arccos(c[gb, gr, gc]))
            p_drop = ((ang - rg.graze_start_deg) / (rg.graze_end_deg - rg.graze_start_deg)).clamp(0, 1)
            drop = torch.rand(len(gb), generator=gen, device=z.device) < p_drop
            keep[gb[drop], gr[drop], gc[drop]] = False
        out = torch.where(keep, zn, torch.zeros_like(zn))
    if squeeze:
        out = out[0]
    return out.numpy() if as_numpy else out


def to_uint16(depth_m, depth_scale: float = 1000.0):
    """Depth PNG values: round(depth * depth_scale), 0 stays 0, clipped to uint16 (1 mm steps at scale 1000)."""
    z = torch.as_tensor(depth_m)
    return torch.round(z * depth_scale).clamp(0, 65535).to(torch.int32).numpy().astype(np.uint16)
