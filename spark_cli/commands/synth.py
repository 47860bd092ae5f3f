"""`spark synth`: render a synthetic multi-camera RGB-D rig with exact ground truth (docs/synthetic.md)."""

import dataclasses
from pathlib import Path

import click

from spark_cli.commands.common import config_option, make_config


@click.command("synth")
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--scene", default=None, help="structured | complex | dynamic | random (a room family drawn from --seed, docs/synthetic.md)")
@click.option("--cams", type=int, default=None, help="Number of cameras (ring layout; with --scene random: instead of the drawn 4-16).")
@click.option("--frames", type=int, default=None, help="Number of synchronized frames.")
@click.option("--width", type=int, default=None, help="Image width, px.")
@click.option("--height", type=int, default=None, help="Image height, px.")
@click.option("--fps", type=float, default=None, help="Frame rate (drives the dynamic objects' motion).")
@click.option("--noise", default=None, help="Depth noise model: none | kinect | realsense | kinect-steps | stereo | multipath (docs/synthetic.md).")
@click.option("--seed", type=int, default=None, help="Scene, layout and noise seed (same seed -> same bytes).")
@click.option("--perturb", default=None, help="Disturb rig.yaml extrinsics by exactly ANGLE,DISTANCE, e.g. 5deg,10cm (gt/ stays exact).")
@click.option("--bump", multiple=True, help="CAM@FRAME:ANGLE,DISTANCE, e.g. 3@40:2deg,5cm: camera 3 moves at frame 40 (repeatable).")
@click.option("--color-format", "color_format", default=None, help="png | jpg")
@click.option("--jpeg-quality", "jpeg_quality", type=int, default=None, help="1-100 (with --color-format jpg).")
@click.option("--png-compression", "png_compression", type=int, default=None, help="zlib level 0-9 of the PNGs (speed vs size).")
@click.option("--no-rig-poses", "no_rig_poses", is_flag=True, help="Leave T_world_cam out of rig.yaml (extrinsics unknown; gt/ keeps them).")
@click.option("--room-shape", "random_shape", default=None, help="--scene random: any | box | L | open")
@click.option("--texture", "random_texture", default=None, help="--scene random: any | plain | mixed | textured")
@click.option("--layout", "random_layout", default=None, help="--scene random: any | ring | arc | facing | corners")
@click.option("--people", "random_people", default=None, help="--scene random: any | none | walking")
@click.option("--symmetric", "random_symmetric", default=None, help="--scene random: any | yes | no")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_option
def command(out, scene, cams, frames, width, height, fps, noise, seed, perturb, bump, color_format, jpeg_quality, png_compression,
            no_rig_poses, random_shape, random_texture, random_layout, random_people, random_symmetric, overwrite, config_path):
    """Render OUT: rig.yaml, <cam>/color, <cam>/depth and gt/ (poses, masks, meshes)."""
    from spark_cli.io.outputs import check_output_dir
    from spark_cli.rig.format import load_rig
    from spark_cli.synth import generate
    from spark_cli.synth.random_scene import describe

    check_output_dir(out, "OUT")  # before any rendering (atomic_dir refuses an existing OUT without --overwrite)
    cfg = make_config(
        config_path,
        synth__scene=scene,
        synth__cams=cams,
        synth__frames=frames,
        synth__width=width,
        synth__height=height,
        synth__fps=fps,
        synth__noise=noise,
        synth__seed=seed,
        synth__perturb=perturb,
        synth__bump=";".join(bump) if bump else None,
        synth__color_format=color_format,
        synth__jpeg_quality=jpeg_quality,
        synth__png_compression=png_compression,
        synth__rig_poses=False if no_rig_poses else None,
        synth__random_shape=random_shape,
        synth__random_texture=random_texture,
        synth__random_layout=random_layout,
        synth__random_people=random_people,
        synth__random_symmetric=random_symmetric,
    )
    sc = cfg.synth
    if sc.scene == "random" and cams is not None:  # --cams replaces the drawn camera count
        sc = dataclasses.replace(sc, random_cams=cams)
    path = generate(Path(out), sc, progress=True, overwrite=overwrite)
    n = len(load_rig(path).cameras)
    click.echo(f"wrote {path} ({n} cameras x {sc.frames} frames, {sc.scene}, noise {sc.noise})"
               + (f"; drawn: {describe(path)}" if sc.scene == "random" else ""))
