"""`spark eval`: the paper's metrics for SPARK and the baselines on the same frames, as tables and plots."""

from __future__ import annotations

import contextlib

import click

from spark_cli.commands.common import config_option, engine_options, make_config


@click.command("eval")
@click.argument("rigs", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--fused", type=click.Path(file_okay=False), default=None, help="Evaluate what `spark fuse` wrote here (frame_NNNNNN.ply) as the spark method instead of running it.")
@click.option("--extrinsics", type=click.Path(dir_okay=False), default=None, help="Extrinsics JSON every method fuses with (from `spark calibrate`); default: rig.yaml T_world_cam.")
@click.option("--methods", default=None, help="Comma-separated: spark,spark-stateless,raw,raw-cut,open3d-naive,open3d-tsdf (default: eval.methods; spark has the temporal stage unless temporal.stateless, spark-stateless never).")
@click.option("--ablate", is_flag=True, help="Also calibrate with each loss variant (prior only, no L_geo, no L_temp, full), like Table II.")
@click.option("--sweep-cams", default=None, help="Measure FPS with the first N cameras for each N, e.g. 1,2,4,6,8 (Tables VI/VII).")
@click.option("--sweep-depth-cut", "sweep_depth_cut", is_flag=False, flag_value="default", default=None, help="Also run every baseline at each depth cut (metres or none, e.g. 2.5,3,none; alone: eval.depth_cuts) and report it at its best F-score and at SPARK's recall.")
@click.option("--depth-cut", "eval__depth_cut", type=float, default=None, help="Cut (m) of raw-cut, open3d-naive, open3d-tsdf (eval.depth_cut, Open3D's 3.0; 0 = none).")
@click.option("--frames", default=None, help="Frame range A:B (B exclusive); default all.")
@click.option("--device", "fuse__device", default=None, help="auto | cpu | cuda for spark (fuse.device).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="eval-report", show_default=True, help="Report directory: report.json, report.md, *.png.")
@engine_options()
@config_option
def command(rigs, fused, extrinsics, methods, ablate, sweep_cams, sweep_depth_cut, eval__depth_cut, frames, fuse__device, out, engine, address, workers, chunk,
            config_path) -> None:
    """Score SPARK and the baselines on RIG(s): E_geom, E_temp, extrinsic error and stability, surface
    accuracy / completeness / outliers and precision / recall / F-score at 1 and 2 cm per range band (with gt),
    FPS. Several RIGs give one table column each."""
    from spark_cli.engine import make_engine
    from spark_cli.io.outputs import check_output_dir
    from spark_cli.metrics.evaluate import evaluate
    from spark_cli.metrics.report import format_main_table

    cfg = make_config(config_path, fuse__device=fuse__device, eval__depth_cut=eval__depth_cut)
    check_output_dir(out, "--out")  # before any scoring, not when the report is written
    eng = make_engine(engine, address, workers, chunk)
    with eng or contextlib.nullcontext():  # a Ray engine connects here and shuts down what it started
        report = evaluate(list(rigs), cfg, out, methods=methods, fused=fused, extrinsics=extrinsics, ablate=ablate, sweep_cams=sweep_cams, frames=frames,
                          sweep_depth_cut=sweep_depth_cut, engine=eng)
    click.echo(format_main_table(report))
    click.echo(f"report: {out}/report.md, {out}/report.json, plots: {', '.join(report['plots'].values())}")
