"""`spark import FORMAT SRC OUT`: a virtual rig (each chosen frame = one static camera) from a real recording."""

from __future__ import annotations

import click

from spark_cli.commands.common import config_option, make_config

FORMATS = ("redwood", "7scenes", "tum")


@click.command("import")
@click.argument("fmt", metavar="FORMAT", type=click.Choice(FORMATS))
@click.argument("src", type=click.Path(file_okay=False))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--frames", default=None, help="Frame positions to turn into cameras: '0,15,30' or a range 'A:B:S' (0 = first frame of the source).")
@click.option("--cams", type=int, default=None, help="Choose K well-spread, overlapping frames automatically (see docs/dataset-format.md).")
@click.option("--min-overlap", "importer__min_overlap", type=float, default=None, help="With --cams: least share of points two frames must both see [0.3].")
@click.option("--no-extrinsics", is_flag=True, help="Leave T_world_cam out of rig.yaml (the reference poses stay in gt/poses.npz).")
@click.option("--fx", type=float, default=None, help="Focal length x, pixels (default per format).")
@click.option("--fy", type=float, default=None, help="Focal length y, pixels.")
@click.option("--cx", type=float, default=None, help="Principal point x, pixels.")
@click.option("--cy", type=float, default=None, help="Principal point y, pixels.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_option
def command(fmt, src, out, frames, cams, importer__min_overlap, no_extrinsics, fx, fy, cx, cy, overwrite, config_path) -> None:
    """Build a virtual rig in OUT from recording SRC of FORMAT (redwood | 7scenes | tum).

    Each chosen frame becomes a static camera camKK holding frame 000000; its reference pose goes to
    gt/poses.npz and (unless --no-extrinsics) to rig.yaml's T_world_cam. Depth is rewritten in millimetres.
    """
    from spark_cli.rig.importers import import_recording

    cfg = make_config(config_path, importer__min_overlap=importer__min_overlap)
    rig, chosen, seq = import_recording(fmt, src, out, frames=frames, cams=cams, extrinsics=not no_extrinsics, overwrite=overwrite, cfg=cfg.importer, fx=fx, fy=fy, cx=cx, cy=cy)
    names = ", ".join(f"{c.id}={seq.frames[i].name}" for c, i in zip(rig.cameras, chosen))
    click.echo(f"{out}: {len(rig.cameras)} cameras from {fmt} {src} ({len(seq)} frames): {names}")
