"""Ray-cast RGB-D rendering with open3d's RaycastingScene: all cameras' rays in one call.

Ray directions are R [(u-cx)/fx, (v-cy)/fy, 1], not normalized, so t_hit is the z-depth directly (exact, no
per-pixel division). Color is the procedural texture at the interpolated texture-space hit point, shaded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch

from spark_cli.geometry.projection import pixel_grid
from spark_cli.synth.mesh import Mesh
from spark_cli.synth.textures import surface_color


@dataclass
class Hits:
    """Per-pixel render of B cameras: depth (B,H,W) float32 m (0 = miss), color (B,H,W,3) uint8 RGB,
    cos (B,H,W) float32 |cos| of the incidence angle, hit (B,H,W) bool."""

    depth: torch.Tensor
    color: torch.Tensor
    cos: torch.Tensor
    hit: torch.Tensor


def make_rays(poses: np.ndarray, K: np.ndarray, height: int, width: int) -> torch.Tensor:
    """(B,H,W,6) float32 rays [origin, direction] with direction z-component 1 in the camera frame."""
    u, v = pixel_grid(height, width, dtype=torch.float64)
    d_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)  # (H,W,3)
    P = torch.as_tensor(np.asarray(poses), dtype=torch.float64).reshape(-1, 4, 4)
    d = torch.einsum("bij,hwj->bhwi", P[:, :3, :3], d_cam)
    o = P[:, None, None, :3, 3].expand_as(d)
    return torch.cat([o, d], -1).to(torch.float32).contiguous()


def rays_at(poses: np.ndarray, K: np.ndarray, b: torch.Tensor, v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(M,6) float32 rays of the pixels (row v, column u) of cameras b (b sorted, as np.nonzero gives it)."""
    out = torch.empty((len(b), 6), dtype=torch.float32)
    out[:, 3] = (u.to(torch.float32) - float(K[0, 2])) / float(K[0, 0])
    out[:, 4] = (v.to(torch.float32) - float(K[1, 2])) / float(K[1, 1])
    out[:, 5] = 1.0
    counts = torch.bincount(b, minlength=len(poses)).tolist()
    k = 0
    for i, n in enumerate(counts):  # one camera's contiguous segment at a time
        if n:
            R = torch.as_tensor(poses[i][:3, :3], dtype=torch.float32)
            out[k : k + n, 3:] = out[k : k + n, 3:] @ R.T
            out[k : k + n, :3] = torch.as_tensor(poses[i][:3, 3], dtype=torch.float32)
            k += n
    return out


class MeshRaycaster:
    """One mesh in a RaycastingScene plus what shading needs (texture coordinates, object ids)."""

    def __init__(self, mesh: Mesh, seed: int, focal_px: float | None = None):
        self.mesh = mesh
        self.seed = seed
        self.focal_px = focal_px  # for the texture's level of detail (pixel footprint = range / f)
        self.scene = o3d.t.geometry.RaycastingScene()
        if mesh.n_faces:
            self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
            )
        self.tri = torch.from_numpy(mesh.triangles.astype(np.int64))
        self.tex = torch.from_numpy(mesh.tex.astype(np.float32))
        self.obj = torch.from_numpy(mesh.obj.astype(np.int64))

    def cast(self, rays: torch.Tensor, with_color: bool = True, in_front_of: torch.Tensor | None = None) -> Hits:
        """Render rays (...,6). in_front_of: depths (...) of another render; only hits nearer than it get color
        (what compositing will show), which keeps shading the dynamic objects cheap."""
        shape = rays.shape[:-1]
        if not self.mesh.n_faces:
            z = torch.zeros(shape, dtype=torch.float32)
            return Hits(z, torch.zeros(shape + (3,), dtype=torch.uint8), z.clone(), torch.zeros(shape, dtype=torch.bool))
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays.numpy()))
        t = torch.from_numpy(ans["t_hit"].numpy())
        hit = torch.isfinite(t)
        depth = torch.where(hit, t, torch.zeros_like(t))
        normals = torch.from_numpy(ans["primitive_normals"].numpy())
        d = rays[..., 3:]
        cos = ((normals * d).sum(-1).abs() / d.norm(dim=-1)).where(hit, torch.zeros_like(t))
        color = torch.zeros(shape + (3,), dtype=torch.uint8)
        if not with_color or not bool(hit.any()):
            return Hits(depth, color, cos, hit)
        prim = torch.from_numpy(ans["primitive_ids"].numpy().astype(np.int64))
        uv = torch.from_numpy(ans["primitive_uvs"].numpy())
        if in_front_of is not None:
            vis = hit & ((in_front_of <= 0) | (depth < in_front_of))
            color[vis] = self._shade(prim[vis], uv[vis], normals[vis], self._footprint(t, d, cos)[vis])
        else:
            # Shade every ray (misses use triangle 0, then go black): cheaper than gathering the hits.
            prim = torch.where(hit, prim, torch.zeros_like(prim))
            fp = self._footprint(t, d, cos)
            rgb = self._shade(prim.reshape(-1), uv.reshape(-1, 2), normals.reshape(-1, 3), None if fp is None else fp.reshape(-1)).reshape(shape + (3,))
            color = torch.where(hit[..., None], rgb, color)
        return Hits(depth, color, cos, hit)

    def _footprint(self, t: torch.Tensor, d: torch.Tensor, cos: torch.Tensor) -> torch.Tensor | None:
        """Pixel size on the surface (m): range / f, stretched by 1/sqrt(cos) at slant (geometric mean of axes)."""
        if self.focal_px is None:
            return None
        rng = torch.where(torch.isfinite(t), t, torch.zeros_like(t)) * d.norm(dim=-1)
        return rng / self.focal_px / cos.clamp(min=0.05).sqrt()

    def _shade(self, prim: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, footprint: torch.Tensor | None = None) -> torch.Tensor:
        tri = self.tri[prim]
        # Barycentric interpolation (Embree convention: p = (1-u-v) v0 + u v1 + v v2).
        tex = (1 - uv[:, :1] - uv[:, 1:]) * self.tex[tri[:, 0]] + uv[:, :1] * self.tex[tri[:, 1]] + uv[:, 1:] * self.tex[tri[:, 2]]
        return surface_color(tex, self.obj[prim], normals, self.seed, footprint)


def composite(static: Hits, dynamic: Hits) -> tuple[Hits, torch.Tensor]:
    """Nearest surface of the two renders, and the dynamic mask (pixels whose ray hits a dynamic object first)."""
    dyn = dynamic.hit & (~static.hit | (dynamic.depth < static.depth))
    out = Hits(
        torch.where(dyn, dynamic.depth, static.depth),
        torch.where(dyn[..., None], dynamic.color, static.color),
        torch.where(dyn, dynamic.cos, static.cos),
        static.hit | dynamic.hit,
    )
    return out, dyn
