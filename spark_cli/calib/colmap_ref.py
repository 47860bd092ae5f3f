"""Reference check with COLMAP (pycolmap): SfM on the rig's color images, compared with our extrinsics.

COLMAP knows nothing of metric depth, so its poses are up to a similarity. Scale comes from depth: the
median ratio, over COLMAP's triangulated points seen in each registered image, of the measured depth at
the point's pixel to the point's depth in COLMAP's camera. Rotation and translation then come from a
rigid Umeyama fit of the (scaled) camera centres onto ours (>= 3 cameras), or from the first shared
camera otherwise. Differences are reported per camera. Images are written to a temporary workspace.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np

from spark_cli.config import CalibConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.geometry.conventions import sim3_apply_to_poses, umeyama
from spark_cli.io.extrinsics import Extrinsics
from spark_cli.rig.reader import RigReader


def _cam_from_world(img) -> np.ndarray:
    cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
    M = np.eye(4)
    M[:3, :] = np.asarray(cfw.matrix())
    return M


def run_colmap(images: dict[str, tuple[np.ndarray, np.ndarray]], workdir: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """images: name -> (RGB image, K). Returns name -> (T_world_cam in COLMAP's frame, uv (M,2), depth in COLMAP units (M,))."""
    import pycolmap

    pycolmap.logging.minloglevel = 2  # errors only: COLMAP's INFO stream would bury the report
    img_dir = workdir / "images"
    db = workdir / "database.db"
    by_K: dict[tuple, list[str]] = {}
    for name, (rgb, K) in images.items():
        p = img_dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        by_K.setdefault((K[0, 0], K[1, 1], K[0, 2], K[1, 2]), []).append(name)
    for (fx, fy, cx, cy), names in by_K.items():
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = "PINHOLE"
        ro.camera_params = f"{fx},{fy},{cx},{cy}"
        pycolmap.extract_features(db, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    recs = pycolmap.incremental_mapping(db, img_dir, workdir / "sparse", options=opts)
    if not recs:
        return {}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    out = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        Tcw = _cam_from_world(img)
        uv, z = [], []
        for p2 in img.points2D:
            if p2.has_point3D():
                X = rec.points3D[p2.point3D_id].xyz
                uv.append(p2.xy)
                z.append((Tcw[:3, :3] @ X + Tcw[:3, 3])[2])
        out[img.name] = (se3.inverse(Tcw), np.array(uv).reshape(-1, 2), np.array(z))
    return out


def colmap_check(reader: RigReader, ex: Extrinsics, cfg: CalibConfig, frames: int = 2, progress: bool = True) -> dict:
    """Per-camera rotation (deg) / translation (mm) differences between COLMAP (scaled by depth) and `ex`."""
    ids = list(ex.cam_ids)
    pos = sorted(set(np.linspace(0, len(reader) - 1, max(1, min(frames, len(reader)))).round().astype(int).tolist()))
    fr = [reader[p] for p in pos]
    col = {c.id: k for k, c in enumerate(reader.cameras)}
    images, depth = {}, {}
    for f in fr:
        for cid in ids:
            k = col[cid]
            name = f"{cid}/{f.index:06d}.png"
            images[name] = (f.color[k], f.cameras[k].intrinsics.K)
            depth[name] = f.depth[k]
    with tempfile.TemporaryDirectory(prefix="spark-colmap-") as tmp:
        try:
            res = run_colmap(images, Path(tmp))
        except Exception as e:  # pycolmap raises plain RuntimeErrors on bad input
            raise SparkError(f"COLMAP failed: {e}") from None
    registered = sorted(res)
    missing = sorted(set(images) - set(res))
    ratios = []
    for name, (_, uv, z) in res.items():
        d = depth[name]
        if not len(uv):
            continue
        c = np.clip(np.round(uv[:, 0]).astype(int), 0, d.shape[1] - 1)
        r = np.clip(np.round(uv[:, 1]).astype(int), 0, d.shape[0] - 1)
        ok = (d[r, c] > 0) & (z > 1e-9)
        ratios.append(d[r, c][ok] / z[ok])
    out = {"registered": registered, "not_registered": missing, "cameras": {}}
    if not ratios or not sum(len(x) for x in ratios):
        out["summary"] = f"COLMAP registered {len(registered)} of {len(images)} images; no depth at its points, no comparison"
        return out
    s = float(np.median(np.concatenate(ratios)))
    # One COLMAP pose per camera: its first registered frame (the rig is static over the sampled frames).
    per_cam = {}
    for name in registered:
        per_cam.setdefault(name.split("/")[0], res[name][0])
    common = [c for c in ids if c in per_cam]
    if len(common) < 2:
        out["summary"] = f"COLMAP registered {len(registered)} of {len(images)} images covering {len(common)} camera(s): too few to compare"
        return out
    C = np.stack([per_cam[c] for c in common])
    C[:, :3, 3] *= s
    ours = np.stack([ex.poses[ids.index(c)] for c in common])
    if len(common) >= 3:
        _, R, t = umeyama(C[:, :3, 3], ours[:, :3, 3], with_scale=False)
        aligned = sim3_apply_to_poses(1.0, R, t, C)
    else:
        A = ours[0] @ se3.inverse(C[0])
        aligned = A[None] @ C
    rot, tr = se3.pose_error(aligned, ours)
    for c, a, b in zip(common, rot, tr):
        out["cameras"][c] = {"rot_deg": float(a), "trans_mm": float(1000 * b)}
    out["scale"] = s
    lost = sorted(set(ids) - set(common))
    out["summary"] = (f"registered {len(registered)}/{len(images)} images ({len(common)} cameras"
                      + (f"; not registered: {', '.join(lost)}" if lost else "") + f"), depth scale {s:.4g}; mean difference "
                      f"{np.mean(rot):.3f} deg / {1000 * np.mean(tr):.1f} mm")
    return out
