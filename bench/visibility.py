"""What recall's "visible gt surface" definition changes: ray-cast visibility alone vs ray-cast + a sensor reading.

    .venv/bin/python bench/visibility.py [--rig data/samples/dynamic8] [--frame 0]

Samples the static gt mesh like spark eval (eval.gt_samples, seed eval.seed), and counts the samples a camera sees
(in the image, not occluded) with and without the test that the sensor returned a depth at that pixel; the samples
only the ray cast sees, by the depth of the nearest camera that sees them; and the raw merge's recall under both
definitions (docs/metrics.md, "Which gt surface recall asks for").
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sample_frame import one_frame  # noqa: E402
from spark_cli.baselines import METHODS  # noqa: E402
from spark_cli.metrics.surface import FrameSurface, SurfaceGT, observer_depth, surface_metrics  # noqa: E402



def main(argv=None) -> dict:
    args, ec, reader, f, gt = one_frame(__doc__, argv)
    poses = gt.poses(reader.rig.ids)[f.index]
    surf = SurfaceGT(gt.scene_mesh_path, ec.gt_samples, ec.seed)
    fs = surf.frame(None, f.K, poses, f.depth, ec.visible_tol, f.index)
    s = surf.static_samples
    z_cast = observer_depth(s, fs.scene, f.K, poses, None, ec.visible_tol)
    z_read = observer_depth(s, fs.scene, f.K, poses, f.depth, ec.visible_tol)
    only = np.isfinite(z_cast) & ~np.isfinite(z_read)
    edges = [0, 2.0, 3.5, 5.0, np.inf]
    hist = np.histogram(z_cast[only], edges)[0]
    print(f"{args.rig} frame {f.index}: {len(s)} static gt samples; ray-cast visible {np.isfinite(z_cast).mean():.3f}, "
          f"and with a sensor reading {np.isfinite(z_read).mean():.3f}")
    print(f"seen by the ray cast only ({int(only.sum())}, {only.sum() / max(1, np.isfinite(z_cast).sum()):.1%} of the ray-cast visible), by nearest-camera depth: "
          + ", ".join(f"{a:g}-{b:g} m: {n}" for a, b, n in zip(edges, edges[1:], hist)))
    cast_fs = FrameSurface(fs.scene, None, s[np.isfinite(z_cast)], z_cast[np.isfinite(z_cast)], fs.cameras)
    raw = METHODS["raw"](f, poses).points
    a = surface_metrics(raw, fs, ec.outlier_dist, ec.completeness_dist, ec.max_points, ec.seed)
    b = surface_metrics(raw, cast_fs, ec.outlier_dist, ec.completeness_dist, ec.max_points, ec.seed)
    print(f"raw merge recall at 1 cm / 2 cm: {a['r_1cm']:.3f} / {a['r_2cm']:.3f} with a sensor reading required, {b['r_1cm']:.3f} / {b['r_2cm']:.3f} by the ray cast alone")
    return {"visible_cast": float(np.isfinite(z_cast).mean()), "visible_read": float(np.isfinite(z_read).mean()), "only_cast_by_depth": hist.tolist(), "raw_recall": [a["r_1cm"], a["r_2cm"], b["r_1cm"], b["r_2cm"]]}


if __name__ == "__main__":
    main()
