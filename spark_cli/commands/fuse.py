"""`spark fuse`: confidence-driven per-frame multi-view fusion (FUSE-Flow) of a rig into PLY clouds."""

from __future__ import annotations

import click

from spark_cli.commands.common import config_option, make_config
from spark_cli.rig.reader import parse_frames


@click.command("fuse")
@click.argument("rig", type=click.Path(file_okay=False))
@click.option("--cams", default=None, help="First N cameras ('8') or a list of indices/ids ('0,2,5'). Default: all.")
@click.option("--extrinsics", type=click.Path(dir_okay=False), default=None, help="Extrinsics JSON from `spark calibrate` (default: rig.yaml).")
@click.option("--frames", default=None, help="Frame range A:B (B exclusive). Default: all.")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None, help="Output directory (default: RIG/fused).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Torch device (default: fuse.device).")
@click.option("--voxel", type=float, default=None, help="Optional output voxel size in metres (0 = none).")
@click.option("--format", "fmt", type=click.Choice(["ply", "npz"]), default=None, help="Output format per frame.")
@click.option("--compile/--no-compile", "compile_", default=None, help="torch.compile the kernels (CPU: ~2x faster after 15-35 s of compiling). Default: fuse.compile (auto: on from 20 frames).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@config_option
def command(rig, cams, extrinsics, frames, out, device, voxel, fmt, compile_, no_progress, config_path):
    """Fuse every frame of RIG independently into OUT/frame_NNNNNN.ply and OUT/summary.json."""
    from pathlib import Path

    from spark_cli.pipeline import FusePipeline

    cfg = make_config(config_path, fuse__device=device, fuse__voxel=voxel, fuse__format=fmt, fuse__compile=None if compile_ is None else ("on" if compile_ else "off"))
    out_dir = Path(out) if out else Path(rig) / "fused"
    s = FusePipeline(rig, cfg, cams=cams, frames=parse_frames(frames), extrinsics_path=extrinsics, out_dir=out_dir).run(progress=not no_progress)
    click.echo(
        f"fused {s['frames']} frames x {s['cameras']} cameras on {s['device']}: {s['mean_points_per_frame']:.0f} points/frame, "
        f"compute {s['compute_fps']:.2f} FPS, end-to-end {s['end_to_end_fps']:.2f} FPS -> {out_dir}"
    )
