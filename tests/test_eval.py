"""`spark eval` end to end on the committed sample data/samples/dynamic8 (kept short: 3 frames)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from spark_cli.cli import cli, main
from spark_cli.config import SparkConfig
from spark_cli.io.extrinsics import Extrinsics, save_extrinsics
from spark_cli.metrics.evaluate import evaluate
from spark_cli.rig.format import load_rig
from spark_cli.rig.groundtruth import GroundTruth

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "samples" / "dynamic8"
METRICS = ["e_geom_mm2", "e_geom_rms_mm", "e_temp_mm2", "acc_median_mm", "acc_mean_mm", "completeness", "outlier_rate", "fps_compute", "fps_end_to_end",
           "p_1cm", "r_1cm", "f_1cm", "p_2cm", "r_2cm", "f_2cm"]


def gt_extrinsics(rig_dir, path):
    """The gt per-frame poses as an extrinsics file: isolates fusion quality from calibration quality."""
    ids = load_rig(rig_dir).ids
    series = GroundTruth(rig_dir).poses(ids)
    save_extrinsics(Extrinsics(ids, series[-1], list(range(len(series))), series), path)
    return path


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    ex = gt_extrinsics(SAMPLE, tmp / "gt_extrinsics.json")
    out = tmp / "report"
    # Kept short: no untimed warm-up calls, one timed frame per camera count (TSDF is seconds per frame here).
    (tmp / "fast.yaml").write_text("eval:\n  warmup: 0\n  sweep_frames: 1\n")
    args = ["eval", str(SAMPLE), "--frames", "0:3", "--extrinsics", str(ex), "--sweep-cams", "1,2,16", "--out", str(out), "--config", str(tmp / "fast.yaml")]
    res = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return json.loads((out / "report.json").read_text()), out, res.output


def test_every_metric_finite_for_every_method(sample_run):
    report, _, _ = sample_run
    rig = report["rigs"][0]
    assert rig["frames"] == [0, 1, 2] and rig["gt"]["poses"] and rig["gt"]["scene_mesh"]
    assert list(rig["methods"]) == ["spark", "spark-stateless", "raw", "raw-cut", "open3d-naive", "open3d-tsdf"]
    for name, m in rig["methods"].items():
        for k in METRICS:
            assert m[k] is not None and math.isfinite(m[k]), (name, k, m[k])
        assert 0.0 <= m["completeness"] <= 1.0 and 0.0 <= m["outlier_rate"] <= 1.0
        assert len(m["per_frame"]["e_geom_mm2"]) == 3 and len(m["per_frame"]["e_temp_mm2"]) == 2
        assert sum(b["gt_share"] for b in m["bands"].values()) == pytest.approx(1.0)
        assert m["depth_cut"] == ("3 m" if name in ("raw-cut", "open3d-naive", "open3d-tsdf") else "none")
    assert rig["needs_gt"] == [] and rig["bands"] == {"near": "< 2 m", "mid": "2-3.5 m", "far": "> 3.5 m"}


def test_spark_beats_raw_on_outliers(sample_run):
    m = sample_run[0]["rigs"][0]["methods"]
    assert m["spark"]["outlier_rate"] < m["raw"]["outlier_rate"]


def test_depth_cut_sweep_fair_points(tmp_path):
    """Every baseline at every cut; the sweep's rows at a method's own cut are that method's numbers."""
    ex = gt_extrinsics(SAMPLE, tmp_path / "gt.json")
    cfg = SparkConfig()
    cfg.eval.warmup, cfg.eval.depth_cut_every = 0, 2  # frames 0 and 1 evaluated, the sweep on frame 0 only
    rep = evaluate([SAMPLE], cfg, tmp_path / "out", methods="spark,raw,raw-cut", extrinsics=ex, frames="0:2", progress=False, sweep_depth_cut="2.5,3,none")
    rig = rep["rigs"][0]
    sw, m = rig["depth_cut_sweep"], rig["methods"]
    assert sw["cuts"] == ["2.5 m", "3 m", "none"] and list(sw["families"]) == ["raw"] and sw["frames"] == [0]
    assert sw["spark"]["r_1cm"] == m["spark"]["per_frame"]["r_1cm"][0]  # SPARK compared on the swept frames
    m = {k: {x: v["per_frame"][x][0] for x in ("p_1cm", "r_1cm", "f_2cm", "outlier_rate")} for k, v in m.items()}  # frame 0
    rows = sw["families"]["raw"]["rows"]
    # a longer cut keeps a superset of the readings: points and recall never drop
    assert [r["points_per_frame"] for r in rows] == sorted(r["points_per_frame"] for r in rows)
    assert [r["r_1cm"] for r in rows] == sorted(r["r_1cm"] for r in rows)
    for row, method in ((rows[1], "raw-cut"), (rows[2], "raw")):
        for k in ("p_1cm", "r_1cm", "f_2cm", "outlier_rate"):
            assert row[k] == pytest.approx(m[method][k]), (method, k)
    fp = sw["families"]["raw"]["1cm"]
    assert fp["best"]["f"] == max(r["f_1cm"] for r in rows)
    a = fp["at_spark_recall"]
    assert a["recall"] == m["spark"]["r_1cm"]
    bands = rig["methods"]
    if a["precision"] is not None:
        lo, hi = sorted(r["p_1cm"] for r in rows if r["cut_label"] in a["between"])
        assert lo <= a["precision"] <= hi
    # a 3 m cut leaves (almost) nothing of the surface whose nearest measuring camera is beyond 3.5 m
    assert bands["raw-cut"]["bands"]["far"]["r_1cm"] < 0.01 < bands["raw"]["bands"]["far"]["r_1cm"]
    assert (tmp_path / "out" / "depth_cut_sweep.png").read_bytes()[:4] == b"\x89PNG"
    assert "Depth-cut sweep" in (tmp_path / "out" / "report.md").read_text()


def test_extrinsics_section_against_gt(sample_run):
    ext = sample_run[0]["rigs"][0]["extrinsics"]
    # the gt poses themselves: zero error at every frame (per-frame series, so the bump is followed too)
    assert ext["extrinsics file"]["rot_deg"]["max"] < 1e-4 and ext["extrinsics file"]["trans_mm"]["max"] < 1e-3
    # the sample's rig.yaml is perturbed: a clearly non-zero error
    assert ext["rig.yaml"]["rot_deg"]["mean"] > 0.1 and ext["rig.yaml"]["trans_mm"]["mean"] > 1.0


def test_report_files_plots_and_console(sample_run):
    report, out, console = sample_run
    for name in ["per_frame_metrics.png", "extrinsics_error.png", "fps_vs_cams.png"]:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    md = (out / "report.md").read_text()
    assert "E_geom (mm², Eq. 17; Table IV)" in md and "| spark |" in md and "1 cam" in md
    sweep = report["rigs"][0]["sweep"]
    assert sweep["cams"] == [1, 2] and sweep["skipped"] == [16]
    assert all(r["fps_compute"] > 0 for rows in sweep["methods"].values() for r in rows)
    assert "E_geom mm²" in console and "open3d-tsdf" in console and "machine:" in console
    assert report["machine"]["cpu_count"] >= 1 and report["machine"]["device"] in ("cpu", "cuda")


def test_egeom_grows_with_extrinsic_error(tmp_path):
    # Same frames, same method: the perturbed rig.yaml must give a larger E_geom than the gt extrinsics.
    cfg = SparkConfig()
    ex = gt_extrinsics(SAMPLE, tmp_path / "gt.json")
    good = evaluate([SAMPLE], cfg, tmp_path / "a", methods="raw", extrinsics=ex, frames="0:1", progress=False)
    bad = evaluate([SAMPLE], cfg, tmp_path / "b", methods="raw", frames="0:1", progress=False)
    g, b = good["rigs"][0]["methods"]["raw"], bad["rigs"][0]["methods"]["raw"]
    assert "rig.yaml" in bad["rigs"][0]["extrinsics_source"] and "gt.json" in good["rigs"][0]["extrinsics_source"]
    assert b["e_geom_mm2"] > 1.2 * g["e_geom_mm2"] and b["multi_view_frac"] < g["multi_view_frac"]
    assert b["outlier_rate"] > g["outlier_rate"]


def test_rig_without_gt_gets_what_is_computable(tmp_path):
    rig = tmp_path / "nogt"
    rig.mkdir()
    (rig / "rig.yaml").write_text((SAMPLE / "rig.yaml").read_text())
    for cam in load_rig(SAMPLE).ids:
        (rig / cam).symlink_to(SAMPLE / cam)
    rep = evaluate([rig], SparkConfig(), tmp_path / "out", methods="raw", frames="0:2", progress=False)
    r = rep["rigs"][0]
    m = r["methods"]["raw"]
    assert math.isfinite(m["e_geom_mm2"]) and math.isfinite(m["e_temp_mm2"]) and m["fps_compute"] > 0
    assert "acc_median_mm" not in m and "completeness" not in m
    assert any("gt/poses.npz" in line for line in r["needs_gt"]) and any("gt/scene.ply" in line for line in r["needs_gt"])
    assert "rot_deg" not in r["extrinsics"]["rig.yaml"] and r["extrinsics"]["rig.yaml"]["stability_deg"]["max"] == 0.0
    assert (tmp_path / "out" / "report.md").is_file() and not (tmp_path / "out" / "extrinsics_error.png").exists()


def test_bad_input_is_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", str(SAMPLE), "--methods", "raw,magic", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("spark: error:") and "unknown method 'magic'" in err and "\n" not in err
    with pytest.raises(SystemExit) as e:
        main(["eval", str(SAMPLE), "--fused", str(tmp_path), "--methods", "spark", "--frames", "0:1", "--out", str(tmp_path / "y")])
    assert e.value.code == 2
    assert "frame_000000.ply" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["eval", str(SAMPLE), "--methods", "raw", "--sweep-depth-cut", "3,far", "--out", str(tmp_path / "z")])
    assert e.value.code == 2 and "depth cuts are comma-separated metres" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["eval", str(SAMPLE), "--methods", "spark", "--sweep-depth-cut", "--frames", "0:1", "--out", str(tmp_path / "w")])
    assert e.value.code == 2 and "sweeps the baselines" in capsys.readouterr().err


def test_fused_dir_scored_like_the_same_cloud_run_live(tmp_path):
    # Write raw's output as spark fuse would (frame_NNNNNN.ply); evaluated with --fused, the "spark" row must
    # score exactly what raw scores live on the same frames (same points -> same metrics).
    from spark_cli.baselines import METHODS
    from spark_cli.io.extrinsics import load_extrinsics
    from spark_cli.io.ply import write_ply
    from spark_cli.rig.reader import RigReader

    ex_path = gt_extrinsics(SAMPLE, tmp_path / "gt.json")
    ex = load_extrinsics(ex_path)
    fused = tmp_path / "fused"
    reader = RigReader(SAMPLE, frames=slice(0, 2))
    for i in range(len(reader)):
        f = reader[i]
        write_ply(fused / f"frame_{f.index:06d}.ply", METHODS["raw"](f, ex.at(f.index, reader.rig.ids)))
    rep = evaluate([SAMPLE], SparkConfig(), tmp_path / "out", methods="spark,raw", fused=fused, extrinsics=ex_path, frames="0:2", progress=False)
    m = rep["rigs"][0]["methods"]
    assert m["spark"]["source"].startswith("read from") and m["spark"]["fps_compute"] is None
    for k in ["e_geom_mm2", "e_temp_mm2", "acc_median_mm", "completeness", "outlier_rate", "points_per_frame"]:
        assert m["spark"][k] == pytest.approx(m["raw"][k], rel=1e-5, abs=1e-9), k


@pytest.mark.slow  # four calibrations: ~10 s alone, ~30 s on the shared machine
def test_ablation_table_full_beats_the_prior(tmp_path):
    # Table II: four calibrations of the same frames from the perturbed rig.yaml (prior "rig": no feature
    # matching, keeps the test fast). The full loss must place every camera and improve on that prior; a
    # variant may give up on cameras (the prior alone does not pass the calibrator's overlap check): then the
    # row says which, instead of a number.
    cfg = SparkConfig()
    cfg.calib.prior = "rig"
    rep = evaluate([SAMPLE], cfg, tmp_path / "out", methods="raw", ablate=True, frames="0:2", progress=False)
    rig = rep["rigs"][0]
    ab = rig["ablation"]
    assert list(ab) == ["prior only", "no L_geo", "no L_temp", "full (SPARK)"]
    for label, e in ab.items():
        assert e["missing_cameras"] or math.isfinite(e["rot_deg"]["mean"]), label
    full, prior = ab["full (SPARK)"], rig["extrinsics"]["rig.yaml"]
    assert full["missing_cameras"] == [] and math.isfinite(full["stability_deg"]["mean"])
    assert full["rot_deg"]["mean"] < prior["rot_deg"]["mean"] and full["trans_mm"]["mean"] < prior["trans_mm"]["mean"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "ablation: full (SPARK)" in md and "not estimated: " in md or all(not e["missing_cameras"] for e in ab.values())


def test_surface_metrics_ignore_the_world_gauge(tmp_path):
    # Correct extrinsics expressed in another world frame (a calibration anchored at its reference camera) must
    # score the same surface accuracy as gt: only relative poses are the calibration's business.
    from spark_cli.geometry import se3

    ids = load_rig(SAMPLE).ids
    G = GroundTruth(SAMPLE).poses(ids)[0]
    W = se3.from_rotvec_t(np.array([0.3, -0.2, 0.5, 1.0, -2.0, 0.5]))  # arbitrary world change
    moved = tmp_path / "moved.json"
    save_extrinsics(Extrinsics(ids, W[None] @ G), moved)
    cfg = SparkConfig()
    a = evaluate([SAMPLE], cfg, tmp_path / "a", methods="raw", extrinsics=gt_extrinsics(SAMPLE, tmp_path / "gt.json"), frames="0:1", progress=False)
    b = evaluate([SAMPLE], cfg, tmp_path / "b", methods="raw", extrinsics=moved, frames="0:1", progress=False)
    ra, rb = a["rigs"][0]["methods"]["raw"], b["rigs"][0]["methods"]["raw"]
    assert ra["acc_median_mm"] < 10
    assert abs(ra["acc_median_mm"] - rb["acc_median_mm"]) < 0.05
    assert abs(ra["outlier_rate"] - rb["outlier_rate"]) < 1e-3
