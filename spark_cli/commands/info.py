"""`spark info RIG`: what a rig directory holds (the numbers come from rig.summary.summarize_rig)."""

from __future__ import annotations

import json

import click

from spark_cli.commands.common import config_option, make_config


def _depth_line(d: dict) -> str:
    if "p50" not in d:
        return f"no valid depth (valid {d['valid_share']:.0%})"
    return f"{d['p5']:.2f} / {d['p50']:.2f} / {d['p95']:.2f} m (p5/median/p95), valid {d['valid_share']:.0%}"


def format_summary(s: dict) -> str:
    gt = s["ground_truth"]
    poses = gt["poses"]
    lines = [
        f"rig        {s['name']}  ({s['root']})",
        f"frames     {s['frames']} at {s['fps']:g} fps = {s['duration_s']:.2f} s",
        f"depth      scale {s['depth_scale']:g} units/m; {_depth_line(s['depth'])} over frames {', '.join(map(str, s['sampled_frames']))}",
        f"color      {'registered to depth' if s['color_registered'] else 'NOT registered to depth'}",
        f"extrinsics T_world_cam in rig.yaml for {s['extrinsics']} cameras" if s["extrinsics"] != "none" else "extrinsics none in rig.yaml",
        "ground truth: "
        + ", ".join(
            [
                f"poses {poses['frames']}x{len(poses['cameras'])}" + ("" if poses["matches_rig"] else " (DO NOT MATCH the rig's cameras/frames)") if poses else "no poses",
                f"masks ({len(gt.get('mask_cameras', []))} cameras)" if gt["masks"] else "no masks",
                "scene mesh" if gt["scene_mesh"] else "no scene mesh",
                f"{gt['dynamic_meshes']} dynamic meshes" if gt["dynamic_meshes"] else "no dynamic meshes",
            ]
        ),
        f"cameras    {len(s['cameras'])}",
    ]
    for c in s["cameras"]:
        k = c["intrinsics"]
        dist = " +distortion" if k["distortion"] else ""
        ext = " T_world_cam" if c["T_world_cam"] is not None else ""
        lines.append(f"  {c['id']:<8} {c['width']}x{c['height']}  fx {k['fx']:.1f} fy {k['fy']:.1f} cx {k['cx']:.1f} cy {k['cy']:.1f}{dist}{ext}  depth {_depth_line(c['depth'])}")
    return "\n".join(lines)


@click.command("info")
@click.argument("rig", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--sample-frames", "reader__summary_frames", type=int, default=None, help="Frames sampled for depth statistics [3].")
@click.option("--check", is_flag=True, help="Also decode every frame (finds truncated or mis-sized images anywhere).")
@config_option
def command(rig, as_json, reader__summary_frames, check, config_path) -> None:
    """Summarize rig directory RIG: cameras, frames, depth range, calibration and ground truth."""
    from spark_cli.rig.summary import summarize_rig
    from spark_cli.rig.validation import validate_rig

    cfg = make_config(config_path, reader__summary_frames=reader__summary_frames)
    if check:
        validate_rig(rig, deep=True, progress=True)
    s = summarize_rig(rig, cfg.reader.summary_frames)
    click.echo(json.dumps(s, indent=1) if as_json else format_summary(s))
