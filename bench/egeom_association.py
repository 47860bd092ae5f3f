"""Why E_geom takes camera i's observation along its ray, not its nearest back-projected point (docs/metrics.md).

    .venv/bin/python bench/egeom_association.py [--rig data/samples/dynamic8] [--frame 0]

The raw merge of one frame, fused once with the gt poses and once with the rig's perturbed rig.yaml, scored by
(a) a nearest-neighbour E_geom: camera i's reconstruction of output point p = camera i's back-projected point nearest
to p, within 10 mm; (b) spark eval's E_geom along the ray (eval.assoc_radius, 50 mm). Prints E_geom (mm^2) and the
share of output points with two or more observations for both extrinsics.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sample_frame import one_frame  # noqa: E402
from spark_cli.baselines import METHODS  # noqa: E402
from spark_cli.metrics.geom import CameraObservations, geometric_consistency, subsample  # noqa: E402
from spark_cli.rig.reader import Frame  # noqa: E402



def nearest_neighbour_egeom(points: np.ndarray, frame: Frame, poses: np.ndarray, radius: float, max_points: int, seed: int) -> tuple[float, float]:
    """(E_geom mm^2, share of points with >= 2 observations) with gamma_i(p) = camera i's nearest point to p."""
    q = subsample(points, max_points, seed)
    gammas, valid = [], []
    for i, cam in enumerate(frame.cameras):
        one = Frame(frame.index, frame.timestamp, [cam], [frame.color[i]], [frame.depth[i]])
        pts = METHODS["raw"](one, poses[i : i + 1]).points.astype(np.float64)
        d, j = cKDTree(pts).query(q, k=1, distance_upper_bound=radius)
        ok = np.isfinite(d)
        g = np.zeros_like(q)
        g[ok] = pts[j[ok]]
        gammas.append(g)
        valid.append(ok)
    G, V = np.stack(gammas, 1), np.stack(valid, 1)
    keep = V.sum(1) >= 2
    G, V = G[keep], V[keep]
    mean = (G * V[..., None]).sum(1) / V.sum(1, keepdims=True)
    dev = (((G - mean[:, None]) ** 2).sum(-1) * V).sum(1) / V.sum(1)
    return float(dev.mean() * 1e6), float(keep.mean())


def main(argv=None) -> dict:
    args, ec, reader, f, truth = one_frame(__doc__, argv)
    gt = truth.poses(reader.rig.ids)[f.index]
    rig_yaml = np.stack([c.T_world_cam for c in reader.cameras])
    out = {}
    for name, poses in (("gt extrinsics", gt), ("rig.yaml", rig_yaml)):
        raw = METHODS["raw"](f, poses).points.astype(np.float64)
        nn = nearest_neighbour_egeom(raw, f, poses, 0.01, ec.max_points, ec.seed)
        ray = geometric_consistency(raw, CameraObservations(f.depth, f.K, poses), ec.assoc_radius, ec.max_points, ec.seed)
        out[name] = {"nn_10mm": nn, "ray_50mm": (ray.mm2, ray.counted / ray.queried)}
        print(f"{name:14s} nearest neighbour (10 mm): E_geom {nn[0]:.1f} mm^2, {nn[1]:.2f} multi-view;  along the ray "
              f"({ec.assoc_radius * 1000:.0f} mm): E_geom {ray.mm2:.1f} mm^2, {ray.counted / ray.queried:.2f} multi-view")
    return out


if __name__ == "__main__":
    main()
