"""`spark run RIG`: the live loop - GMAC online + FUSE-Flow per frame, as the frames arrive (docs/live.md)."""

from __future__ import annotations

import click

from spark_cli.commands.common import config_option, make_config
from spark_cli.rig.reader import parse_frames


@click.command("run")
@click.argument("rig", type=click.Path(file_okay=False))
@click.option("--cams", default=None, help="First N cameras ('8') or a list of indices/ids ('0,2,5'). Default: all.")
@click.option("--extrinsics", type=click.Path(dir_okay=False), default=None,
              help="Start from these extrinsics (JSON from `spark calibrate`/`spark run`). Default: calibrate from nothing on the first frames (calib.prior).")
@click.option("--frames", default=None, help="Frame range A:B (B exclusive). Default: all (with --follow: from 0 until the end).")
@click.option("--follow", is_flag=True, help="RIG is being written: process each frame as soon as all its files are complete.")
@click.option("--idle-timeout", type=float, default=None, help="With --follow: stop after this many seconds without a new frame (live.idle_timeout).")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output directory (default: RIG/live).")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None, help="Also save a rerun recording (.rrd) of clouds, camera poses, metrics, events.")
@click.option("--viewer", is_flag=True, help="Spawn the rerun viewer and stream to it (where a display exists).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Torch device of fusion (default: fuse.device).")
@click.option("--format", "fmt", type=click.Choice(["ply", "npz"]), default=None, help="Output format per frame.")
@click.option("--overwrite", is_flag=True, help="Replace what an earlier run wrote in OUT (frames, extrinsics.json, summary.json).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@config_option
def command(rig, cams, extrinsics, frames, follow, idle_timeout, out, rerun_path, viewer, device, fmt, overwrite, no_progress, config_path):
    """Calibrate online and fuse every frame of RIG with that frame's extrinsics: OUT/frame_NNNNNN.ply,
    OUT/extrinsics.json (per frame), OUT/summary.json. Ctrl-C / SIGTERM stop cleanly."""
    from spark_cli.live.session import run_live

    cfg = make_config(config_path, fuse__device=device, fuse__format=fmt, live__idle_timeout=idle_timeout)
    s = run_live(rig, cfg, cams=cams, frames=parse_frames(frames), extrinsics=extrinsics, follow=follow, out_dir=out,
                 rerun_path=rerun_path, viewer=viewer, progress=not no_progress, echo=click.echo,
                 overwrite=overwrite)
    lat = s["latency_ms"]
    click.echo(
        f"ran {s['frames']} frames x {s['cameras']} cameras on {s['device']} ({s['ended']}): {s['mean_points_per_frame']:.0f} points/frame, "
        f"end-to-end {s['end_to_end_fps']:.2f} FPS" + (f" (steady {s['steady_fps']:.2f})" if s["steady_fps"] else "")
        + (f", latency p50 {lat['p50']:.0f} ms p95 {lat['p95']:.0f} ms, lag max {s['lag_frames']['max']} frames" if lat else "")
        + f" -> {s['extrinsics'].rsplit('/', 1)[0]}"
    )
