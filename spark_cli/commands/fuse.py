"""`spark fuse`: confidence-driven per-frame multi-view fusion (FUSE-Flow) of a rig into PLY clouds."""

from __future__ import annotations

import contextlib

import click

from spark_cli.commands.common import config_option, engine_options, make_config
from spark_cli.rig.reader import parse_frames


@click.command("fuse")
@click.argument("rig", type=click.Path(file_okay=False))
@click.option("--cams", default=None, help="First N cameras ('8') or a list of indices/ids ('0,2,5'). Default: all.")
@click.option("--extrinsics", type=click.Path(dir_okay=False), default=None, help="Extrinsics JSON from `spark calibrate` (default: rig.yaml).")
@click.option("--include-failed", is_flag=True, help="Also fuse the cameras the extrinsics file marks failed, at their best-guess pose (default: left out).")
@click.option("--frames", default=None, help="Frame range A:B or A:B:S (B exclusive, every S-th). Default: all.")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None, help="Output directory (default: RIG/fused).")
@click.option("--resume", is_flag=True, help="Continue a stopped run in OUT: frames already complete there are kept, the rest fused.")
@click.option("--overwrite", is_flag=True, help="Replace what an earlier run wrote in OUT (frames, summary, manifest).")
@click.option("--device", "fuse__device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Torch device (default: fuse.device).")
@click.option("--voxel", "fuse__voxel", type=float, default=None, help="Optional output voxel size in metres (0 = none).")
@click.option("--format", "fuse__format", type=click.Choice(["ply", "npz"]), default=None, help="Output format per frame.")
@click.option("--compile/--no-compile", "compile_", default=None, help="torch.compile the kernels (CPU: ~2x faster after 15-35 s of compiling, less when cached). Default: fuse.compile (auto: when the expected work pays for it).")
@click.option("--stateless", "stateless", is_flag=True, default=None, help="No temporal stage: every frame fused from its own depth maps only (the paper's per-frame fusion; temporal.stateless).")
@engine_options(collect=True)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@config_option
def command(rig, cams, extrinsics, include_failed, frames, out, resume, overwrite, fuse__device, fuse__voxel, fuse__format, compile_, stateless, engine, address, workers, chunk, collect, no_progress, config_path):
    """Fuse every frame of RIG into OUT/frame_NNNNNN.ply and OUT/summary.json (per frame, after a temporal
    denoising stage of the input depth unless --stateless; docs/fusion.md "Temporal stage")."""
    from pathlib import Path

    from spark_cli.engine import make_engine
    from spark_cli.pipeline import FusePipeline

    cfg = make_config(config_path, fuse__device=fuse__device, fuse__voxel=fuse__voxel, fuse__format=fuse__format, fuse__compile=None if compile_ is None else ("on" if compile_ else "off"),
                      temporal__stateless=True if stateless else None)
    eng = make_engine(engine, address, workers, chunk, collect)
    out_dir = Path(out) if out else Path(rig) / "fused"
    pipe = FusePipeline(rig, cfg, cams=cams, frames=parse_frames(frames), extrinsics_path=extrinsics, out_dir=out_dir, include_failed=include_failed)
    for c, why in pipe.left_out.items():
        click.echo(f"left out: {c} (calibration failed: {why}); --include-failed fuses it at its best-guess pose")
    for c, why in pipe.included_failed.items():
        click.echo(f"included although calibration failed (--include-failed, best-guess pose): {c} ({why})")
    for c, why in pipe.uncertain.items():
        click.echo(f"warning: {c} is fused but its calibration is uncertain: {why}")
    with eng or contextlib.nullcontext():  # a Ray engine connects here and shuts down what it started
        s = pipe.run(progress=not no_progress, resume=resume, overwrite=overwrite, engine=eng)
    resumed = f" ({s['resumed_frames']} kept from the earlier run)" if s["resumed_frames"] else ""
    click.echo(
        f"fused {s['frames']} frames{resumed} x {s['cameras']} cameras on {s['device']} ({s['engine']}, {s['workers']} worker(s)): "
        f"{s['mean_points_per_frame']:.0f} points/frame, compute {s['compute_fps']:.2f} FPS, end-to-end {s['end_to_end_fps']:.2f} FPS -> {out_dir}"
        + (f"; left out (calibration failed): {', '.join(s['left_out'])}" if s.get("left_out") else "")
        + (f"; calibration uncertain: {', '.join(s['uncertain'])}" if s.get("uncertain") else "")
    )
