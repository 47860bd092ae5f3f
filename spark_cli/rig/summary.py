"""What a rig directory holds (`spark info`): cameras, frames, depth statistics and available ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader

PERCENTILES = (1, 5, 50, 95, 99)


def sample_positions(n: int, k: int) -> list[int]:
    """k frame positions spread evenly over n frames, first and last included."""
    if n <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, max(1, min(k, n)))})


def _depth_stats(depths: list[np.ndarray]) -> dict:
    d = np.concatenate([x.ravel() for x in depths])
    valid = d[d > 0]
    out = {"valid_share": float(valid.size / max(d.size, 1))}
    if valid.size:
        out.update({f"p{p}": float(v) for p, v in zip(PERCENTILES, np.percentile(valid, PERCENTILES))})
        out.update(min=float(valid.min()), max=float(valid.max()))
    return out


def summarize_rig(root: str | Path, sample_frames: int = 3) -> dict:
    """Summary of the rig at `root` (validated: frame lists, and the sampled frames decoded).

    Depth statistics are in metres over the valid (non-zero) pixels of `sample_frames` evenly spread frames.
    """
    reader = RigReader(root, color=False)
    rig = reader.rig
    n = len(reader)
    positions = sample_positions(n, sample_frames)
    per_cam: list[list[np.ndarray]] = [[] for _ in rig.cameras]
    for frame in reader.stream(positions):
        for c, d in enumerate(frame.depth):
            per_cam[c].append(d)
    cams = []
    for c, cam in enumerate(rig.cameras):
        k = cam.intrinsics
        cams.append(
            {
                "id": cam.id,
                "width": cam.width,
                "height": cam.height,
                "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "distortion": k.distortion},
                "T_world_cam": None if cam.T_world_cam is None else np.asarray(cam.T_world_cam).tolist(),
                "depth": _depth_stats(per_cam[c]),
            }
        )
    gt = GroundTruth(root)
    gt_info = {"poses": None, "masks": False, "scene_mesh": False, "dynamic_meshes": 0}
    if gt.exists():
        if gt.has_poses:
            P = gt.poses()
            gt_info["poses"] = {"frames": int(P.shape[0]), "cameras": gt.cam_ids, "matches_rig": gt.cam_ids == rig.ids and P.shape[0] in (1, n)}
        gt_info["masks"] = gt.has_masks
        gt_info["mask_cameras"] = sorted(p.name for p in (gt.dir / "masks").iterdir() if p.is_dir()) if gt.has_masks else []
        gt_info["scene_mesh"] = gt.scene_mesh_path is not None
        gt_info["dynamic_meshes"] = len(list((gt.dir / "dynamic").glob("*.ply"))) if (gt.dir / "dynamic").is_dir() else 0
    with_ext = [c.id for c in rig.cameras if c.T_world_cam is not None]
    return {
        "root": str(Path(root)),
        "name": rig.name,
        "cameras": cams,
        "frames": n,
        "fps": rig.fps,
        "duration_s": n / rig.fps,
        "depth_scale": rig.depth_scale,
        "color_registered": rig.color_registered,
        "extrinsics": "all" if len(with_ext) == len(rig.cameras) else ("none" if not with_ext else f"{len(with_ext)} of {len(rig.cameras)}"),
        "sampled_frames": [reader.indices[p] for p in positions],
        "depth": _depth_stats([d for ds in per_cam for d in ds]),
        "ground_truth": gt_info,
    }
