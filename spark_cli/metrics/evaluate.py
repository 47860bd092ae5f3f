"""`spark eval`: run (or read) every method on the same frames and extrinsics, score them all with the same
metrics (docs/metrics.md), and write report.json / report.md / plots.

One rig = one column of the paper-style tables (its scene type); several rigs give several columns.
"""

from __future__ import annotations

import datetime
import json
import time
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from spark_cli import __version__
from spark_cli.baselines import METHODS as BASELINES
from spark_cli.baselines import TSDFGrid, cut_label, default_cut, family, make_baseline, parse_cuts
from spark_cli.calib.runner import calibrate
from spark_cli.config import SparkConfig
from spark_cli.errors import SparkError, notice
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.fuseflow import FuseFlow
from spark_cli.fusion.temporal import FrameTemporal, moved_events
from spark_cli.geometry import se3
from spark_cli.io.extrinsics import Extrinsics, load_extrinsics
from spark_cli.io.ply import read_cloud
from spark_cli.metrics.extrinsics import extrinsic_errors
from spark_cli.metrics.fps import FrameTimer, machine_info, resolve_device, stopwatch
from spark_cli.metrics.geom import CameraObservations, geometric_consistency, subsample
from spark_cli.metrics.report import clean_json, write_report
from spark_cli.metrics.depthcut import fair_points
from spark_cli.metrics.surface import FSCORE_TAUS, SurfaceGT, band_labels, band_summary, surface_metrics, tau_key
from spark_cli.metrics.lag import moving_lag
from spark_cli.metrics.temporal import temporal_stability
from spark_cli.rig.format import RigSpec, frame_name, load_rig
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import Frame, RigReader, parse_frames


# Calibration variants of the ablation (paper Table II), in table order.
ABLATION = {"prior": "prior only", "no_geo": "no L_geo", "no_temp": "no L_temp", "full": "full (SPARK)"}
FUSED_EXTS = (".ply", ".npz")  # what spark fuse writes: DIR/frame_NNNNNN.<fuse.format>

Method = Callable[[Frame, np.ndarray], FusedCloud]
# Per-frame surface metrics against gt (metrics/surface.py), averaged over frames in the summary.
SPARK_METHODS = ("spark", "spark-stateless")  # SPARK with the temporal stage (unless temporal.stateless) and without
SURFACE_KEYS = ("acc_median_mm", "acc_mean_mm", "completeness", "outlier_rate", *(f"{x}_{tau_key(t)}" for t in FSCORE_TAUS for x in "prf"))


LAG_KEYS = ("lag_mm", "lag_points", "static_acc_median_mm")  # per frame, with gt (metrics/lag.py)


def parse_methods(spec: str) -> list[str]:
    names = [m.strip() for m in spec.split(",") if m.strip()]
    known = [*SPARK_METHODS, *BASELINES]
    for m in names:
        if m not in known:
            raise SparkError(f"unknown method '{m}' (known: {', '.join(known)})")
    if not names:
        raise SparkError("--methods is empty")
    return list(dict.fromkeys(names))


def parse_counts(spec: str | None) -> list[int]:
    if not spec:
        return []
    try:
        counts = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise SparkError(f"--sweep-cams must be comma-separated camera counts like 1,2,4, got {spec!r}") from None
    if any(c < 1 for c in counts):
        raise SparkError(f"--sweep-cams counts must be >= 1, got {spec!r}")
    return counts


def make_method(name: str, cfg: SparkConfig, cameras, device: str, tsdf_grid: TSDFGrid | None = None) -> Method:
    """The fuse function of one method: (frame, poses (N,4,4)) -> FusedCloud. Baselines run at their default
    depth cut (eval.depth_cut for raw-cut and Open3D, none for raw); TSDF runs may share one grid. `spark` has
    the temporal stage in front (a TemporalMethod: frames must come in order), `spark-stateless` not."""
    if name == "spark" and not cfg.temporal.stateless:
        ff = FuseFlow(cfg.fuse, cameras, device=device)
        return TemporalMethod(ff, FrameTemporal(cfg.temporal, cfg.fuse, device, ff.compiled))
    if name in SPARK_METHODS:
        return FuseFlow(cfg.fuse, cameras, device=device).fuse_frame
    return make_baseline(name, cfg.eval.baseline_voxel, default_cut(name, cfg.eval.depth_cut), cfg.eval.tsdf_min_views, tsdf_grid)


class TemporalMethod:
    """SPARK with its temporal stage: (frame, poses) -> FusedCloud for consecutive reader positions."""

    def __init__(self, fuser: FuseFlow, stage: FrameTemporal):
        self.fuser, self.stage = fuser, stage
        self.events: dict[int, set[int]] = {}  # GMAC's `moved` events of the extrinsics file: {frame: camera indices}

    def __call__(self, frame: Frame, poses: np.ndarray) -> FusedCloud:
        return self.fuser.fuse_frame(self.stage(frame, poses, self._moved(frame)), poses)

    def _moved(self, frame: Frame) -> list[str]:
        return [frame.cameras[k].id for k in self.events.get(frame.index, ()) if k < len(frame.cameras)]

    def reset(self) -> None:
        self.stage.reset()

    def warm(self, reader: RigReader, first: int, poses_at) -> None:
        """Step the stage over the depth maps before position `first` that its output there depends on, so that
        a chunk (spark eval --engine ray) scores the frames an in-process run would."""
        self.reset()
        for frame in self.stage.warm(reader, first):
            self.stage(frame, poses_at(frame.index), self._moved(frame))


def method_cut(name: str, cfg: SparkConfig) -> str:
    """How a method treats far readings, for the report."""
    if name in SPARK_METHODS:
        return "none" if cfg.fuse.max_depth <= 0 else cut_label(cfg.fuse.max_depth)
    return cut_label(default_cut(name, cfg.eval.depth_cut))


def score_cloud(pts: np.ndarray, obs: CameraObservations, fs, to_gt: np.ndarray, ec, t: int) -> dict:
    """The per-frame scores of one output cloud (method world, metres): E_geom against the cameras `obs` (the
    poses the method fused with) and, with a gt surface `fs`, the surface metrics after carrying the points into
    the gt world by `to_gt`. Keys: e_geom_mm2 (None: no multi-view point), points, views_frac, SURFACE_KEYS, bands."""
    g = geometric_consistency(pts, obs, ec.assoc_radius, ec.max_points, ec.seed + t)
    out = {"e_geom_mm2": g.mm2 if g.counted else None, "points": int(len(pts)), "views_frac": g.counted / g.queried if g.queried else None}
    if fs is not None:
        out.update(surface_scores(pts, fs, to_gt, ec, t))
    return out


def surface_scores(pts: np.ndarray, fs, to_gt: np.ndarray, ec, t: int) -> dict:
    """Surface metrics (SURFACE_KEYS and the range-band counts) of one cloud in the method world."""
    return surface_metrics(se3.apply(to_gt, pts), fs, ec.outlier_dist, ec.completeness_dist, ec.max_points, ec.seed + t, bands=(ec.band_near, ec.band_far))


def summarize_surface(rec: dict) -> dict:
    """Frame means of SURFACE_KEYS and the pooled range bands of per-frame records (lists per key)."""
    out = {k: _nan_mean(rec[k]) for k in SURFACE_KEYS}
    out["bands"] = band_summary(rec["bands"])
    return out


def method_poses(rig: RigSpec, extrinsics: Path | None) -> tuple[Callable[[int], np.ndarray], str, Extrinsics | None]:
    """Poses the methods fuse with at frame t, and a sentence saying where they come from."""
    if extrinsics is not None:
        ex = load_extrinsics(extrinsics)
        online = " (per-frame series)" if ex.series is not None else ""
        return (lambda t: ex.at(t, rig.ids)), f"extrinsics file {extrinsics}{online}", ex
    missing = [c.id for c in rig.cameras if c.T_world_cam is None]
    if missing:
        raise SparkError(f"rig.yaml has no T_world_cam for {', '.join(missing)}: pass --extrinsics FILE (from spark calibrate)", rig.root / "rig.yaml")
    poses = np.stack([c.T_world_cam for c in rig.cameras])
    return (lambda t: poses), "rig.yaml T_world_cam (no --extrinsics given)", None


def _static_in_gt(a, b, to_gt: np.ndarray, margin: float, q: np.ndarray) -> np.ndarray:
    """Points q (method world) farther than `margin` from the gt dynamic mesh at both frames a and b."""
    g = se3.apply(to_gt, q)
    return (a.dynamic_distance(g) > margin) & (b.dynamic_distance(g) > margin)


def _nan_mean(xs) -> float | None:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def _read_fused(fused: Path, t: int) -> FusedCloud:
    for ext in FUSED_EXTS:
        p = fused / f"frame_{frame_name(t)}{ext}"
        if p.is_file():
            return read_cloud(p)
    raise SparkError(f"no fused output for frame {t} (expected frame_{frame_name(t)}.ply or .npz, as written by spark fuse)", fused / f"frame_{frame_name(t)}.ply")


def _fused_range(fused: Path) -> str:
    """'A:B' spanning the frame_NNNNNN files in `fused` (what spark fuse --frames wrote)."""
    found = sorted(int(p.stem[len("frame_") :]) for ext in FUSED_EXTS for p in fused.glob(f"frame_*{ext}") if p.stem[len("frame_") :].isdigit())
    if not found:
        raise SparkError("no frame_NNNNNN.ply / .npz files (not a spark fuse output directory)", fused)
    return f"{found[0]}:{found[-1] + 1}"


def _fuse_summary(fused: Path | None) -> dict:
    """spark fuse's DIR/summary.json (extrinsics it used, its FPS), or {}."""
    p = None if fused is None else fused / "summary.json"
    if p is None or not p.is_file():
        return {}
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SparkError(f"unreadable summary.json ({e})", p) from None
    return doc if isinstance(doc, dict) else {}


def evaluate_rig(
    root: Path,
    cfg: SparkConfig,
    methods: list[str],
    fused: Path | None = None,
    extrinsics: Path | None = None,
    ablate: bool = False,
    sweep_cams: list[int] | None = None,
    frames: str | None = None,
    progress: bool = True,
    depth_cuts: list | None = None,
    engine=None,
    positions: list[int] | None = None,
    records_only: bool = False,
) -> dict:
    """Every metric of every method on one rig; the dict that becomes one column of the report. depth_cuts:
    sweep every baseline over these cuts (metres, None = no cut) and report its fair points.

    engine: score chunks of frames in the engine's workers (spark_cli/engine/eval_tasks.py); each of them runs
    this function with `positions` (reader positions) and `records_only` (return the per-frame records)."""
    ec = cfg.eval
    device = resolve_device(cfg.fuse.device)
    full = load_rig(root)
    if fused is not None and not frames:
        frames = _fused_range(fused)
    fuse_summary = _fuse_summary(fused)
    ex_note = ""
    if extrinsics is None and str(fuse_summary.get("extrinsics", "")).endswith(".json") and Path(fuse_summary["extrinsics"]).is_file():
        # Score the fused output with the extrinsics spark fuse used (E_geom back-projects with them).
        extrinsics, ex_note = Path(fuse_summary["extrinsics"]), f" (what spark fuse used, from {fused / 'summary.json'})"
    cam_sel = None
    if extrinsics is not None:
        have = load_extrinsics(extrinsics).cam_ids
        if any(c not in have for c in full.ids):
            # A calibration can give up on a camera: evaluate the cameras the file places, and say so.
            cam_sel = [c for c in full.ids if c in have]
            if not cam_sel:
                raise SparkError(f"extrinsics file has none of the rig's cameras ({', '.join(full.ids)})", extrinsics)
    reader = RigReader(root, cams=cam_sel, frames=parse_frames(frames), threads=cfg.reader.threads)
    rig = reader.rig
    if len(reader) == 0:
        raise SparkError(f"no frames selected (--frames {frames})", root)
    ids = rig.ids
    ref = ids.index(cfg.calib.ref) if cfg.calib.ref else 0
    if cfg.calib.ref and cfg.calib.ref not in ids:
        raise SparkError(f"calib.ref camera '{cfg.calib.ref}' not in the rig ({', '.join(ids)})", root / "rig.yaml")
    poses_at, source, ex = method_poses(rig, extrinsics)
    source += ex_note
    gt = GroundTruth(root)
    gt_poses = gt.poses(ids) if gt.has_poses else None
    surf = SurfaceGT(gt.scene_mesh_path, ec.gt_samples, ec.seed) if gt.scene_mesh_path is not None and gt_poses is not None else None
    needs_gt = []
    notes = [] if cam_sel is None else [f"cameras {', '.join(c for c in full.ids if c not in cam_sel)} left out: not in {extrinsics}"]
    if gt_poses is None:
        needs_gt.append("extrinsic rotation/translation error needs gt/poses.npz")
    if surf is None:
        needs_gt.append("accuracy, completeness and outlier rate need gt/scene.ply (and gt/poses.npz for visibility)")
        needs_gt.append(f"E_temp without gt/dynamic/ meshes: points that moved more than {ec.temp_radius * 1000:.0f} mm between frames count as dynamic")
    frame_ids = list(reader.indices)
    if len(frame_ids) < 2:
        notes.append("E_temp and stability need at least 2 frames")
    if gt_poses is not None and max(frame_ids) >= len(gt_poses):
        raise SparkError(f"gt/poses.npz has {len(gt_poses)} frames, the rig has more", gt.dir / "poses.npz")

    grid = TSDFGrid(ec.baseline_voxel)  # every open3d-tsdf run of this rig (main and sweep) fills this one grid
    runners: dict[str, Method | None] = {}
    for m in methods:
        runners[m] = None if (m == "spark" and fused is not None) else make_method(m, cfg, rig.cameras, device, grid)
        if isinstance(runners[m], TemporalMethod) and ex is not None:
            runners[m].events = moved_events(ex.report, ids)
    # Depth-cut sweep: each baseline family once per cut (a main run at the same family and cut is reused).
    families = list(dict.fromkeys(family(m) for m in methods if m not in SPARK_METHODS))
    if depth_cuts and surf is None:
        needs_gt.append("the depth-cut sweep scores precision and recall: it needs gt/scene.ply and gt/poses.npz")
    sweep_runs = {(f, c): make_baseline(f, ec.baseline_voxel, c, ec.tsdf_min_views, grid) for f in families for c in (depth_cuts or [])} if surf is not None else {}
    main_of = {(family(m), default_cut(m, ec.depth_cut)): m for m in methods if m not in SPARK_METHODS and runners[m] is not None}
    per_cut: dict[tuple, dict[str, list]] = {k: {x: [] for x in (*SURFACE_KEYS, "bands", "points")} for k in sweep_runs}
    per: dict[str, dict[str, list]] = {m: {k: [] for k in ("e_geom_mm2", "e_temp_mm2", *SURFACE_KEYS, "bands", "points", "views_frac", "temp_matched_frac", *LAG_KEYS)} for m in methods}
    timers = {m: FrameTimer() for m in methods}
    prev_pts: dict[str, np.ndarray] = {}
    prev_fs = None
    n_swept = len(range(0, len(reader), ec.depth_cut_every))
    bar = tqdm(total=len(reader) * len(methods) + n_swept * len(sweep_runs), desc=f"eval {rig.name}", unit="run", disable=not progress)
    warmed: set[str] = set()
    if positions:  # a chunk of an engine run: stateful methods see the frames before it first
        for m, run in runners.items():
            if hasattr(run, "warm"):
                run.warm(reader, positions[0], poses_at)
                warmed.add(m)
    if engine is not None:  # the same loop, run by the workers on chunks of frames; their records merged here
        from spark_cli.engine.eval_tasks import score_with_engine

        score_with_engine(engine, root, cfg, methods, fused, extrinsics, frames, depth_cuts, len(reader), per, per_cut, timers, bar)
    for i in [] if engine is not None else (range(len(reader)) if positions is None else positions):
        with stopwatch() as sw_read:
            frame = reader[i]
        t = frame.index
        poses = poses_at(t)
        obs = CameraObservations(frame.depth, frame.K, poses)
        # Surface metrics compare against gt meshes in the gt world: carry each method's world there through the
        # reference camera (a gauge change only; the extrinsic error itself is scored separately).
        to_gt = gt_poses[t][ref] @ se3.inverse(poses[ref]) if gt_poses is not None else np.eye(4)
        fs = surf.frame(gt.dynamic_mesh_path(t), frame.K, gt_poses[t], frame.depth, ec.visible_tol, t, ec.assoc_radius) if surf is not None else None
        clouds: dict[str, np.ndarray] = {}
        for m in methods:
            bar.set_postfix_str(f"frame {t} {m}")
            run = runners[m]
            if run is None:
                cloud = _read_fused(fused, t)
            else:
                if m not in warmed:  # first calls pay one-off set-up (allocation, kernels): not timed
                    for _ in range(ec.warmup):
                        run(frame, poses)
                    if hasattr(run, "reset"):  # a temporal model must not have seen this frame already
                        run.reset()
                    warmed.add(m)
                with stopwatch(device) as sw:
                    cloud = run(frame, poses)
                timers[m].add(sw_read.s, sw.s)
            pts = clouds[m] = np.asarray(cloud.points, dtype=np.float64)
            rec = per[m]
            for k, v in score_cloud(pts, obs, fs, to_gt, ec, t).items():
                rec[k].append(v)
            if fs is not None:
                lag = moving_lag(se3.apply(to_gt, subsample(pts, ec.max_points, ec.seed + t)), fs, prev_fs, ec.dynamic_margin)
                rec["lag_mm"].append(lag.mm if lag.points else None)
                rec["lag_points"].append(lag.points)
                rec["static_acc_median_mm"].append(lag.static_median_m * 1000.0 if np.isfinite(lag.static_median_m) else None)
            if m in prev_pts:
                is_static = None
                if fs is not None and prev_fs is not None:
                    is_static = partial(_static_in_gt, prev_fs, fs, to_gt, ec.dynamic_margin)
                r = temporal_stability(prev_pts[m], pts, ec.temp_radius, ec.max_points, ec.seed + t, is_static)
                rec["e_temp_mm2"].append(r.mm2 if r.matched else None)
                rec["temp_matched_frac"].append(r.matched / r.static if r.static else None)
            prev_pts[m] = pts
            bar.update(1)
        for (f, c), run in (sweep_runs.items() if i % ec.depth_cut_every == 0 else ()):  # untimed: quality only
            bar.set_postfix_str(f"frame {t} {f} cut {cut_label(c)}")
            pts = clouds[main_of[(f, c)]] if (f, c) in main_of else np.asarray(run(frame, poses).points, dtype=np.float64)
            rec = per_cut[(f, c)]
            for k, v in surface_scores(pts, fs, to_gt, ec, t).items():
                rec[k].append(v)
            rec["points"].append(int(len(pts)))
            bar.update(1)
        prev_fs = fs
    bar.close()
    if records_only:
        return {"per": per, "per_cut": per_cut, "timers": timers}

    results = {}
    for m in methods:
        rec = per[m]
        geom = [x for x in rec["e_geom_mm2"] if x is not None]
        summary = {
            "e_geom_mm2": _nan_mean(geom),
            "e_geom_rms_mm": float(np.sqrt(np.mean(geom))) if geom else None,
            "e_temp_mm2": _nan_mean(rec["e_temp_mm2"]),
            "lag_mm": _nan_mean(rec["lag_mm"]),  # moving objects: frame mean of the median distance to the current gt dynamic mesh
            "static_acc_median_mm": _nan_mean(rec["static_acc_median_mm"]),
            "points_per_frame": float(np.mean(rec["points"])),
            "multi_view_frac": _nan_mean(rec["views_frac"]),  # share of output points with >= 2 observations
            "temp_matched_frac": _nan_mean(rec["temp_matched_frac"]),  # share of static points with a partner at t+1
        }
        if surf is not None:
            summary.update(summarize_surface(rec))
        summary["depth_cut"] = method_cut(m, cfg)
        if timers[m].compute_s:
            summary.update(timers[m].summary())
        else:  # read from --fused: the timing spark fuse measured itself, if it left one
            summary.update({"fps_compute": fuse_summary.get("compute_fps"), "fps_end_to_end": fuse_summary.get("end_to_end_fps"), "fps_source": f"{fused / 'summary.json'}" if fuse_summary else "not timed"})
        summary["source"] = f"read from {fused}" if runners[m] is None else "run by spark eval"
        summary["per_frame"] = rec
        results[m] = summary

    out = {
        "name": rig.name,
        "path": str(root),
        "frames": frame_ids,
        "cameras": ids,
        "ref_camera": ids[ref],
        "extrinsics_source": source,
        "gt": {"poses": gt_poses is not None, "scene_mesh": gt.scene_mesh_path is not None, "dynamic_meshes": bool(gt.exists() and (gt.dir / "dynamic").is_dir())},
        "static_rule": (
            f"outside {ec.dynamic_margin * 1000:.0f} mm of the gt dynamic mesh at t and t+1, partner within {ec.temp_radius * 1000:.0f} mm"
            if surf is not None
            else f"partner within {ec.temp_radius * 1000:.0f} mm (larger motion = dynamic)"
        ),
        "needs_gt": needs_gt,
        "notes": notes,
        "bands": band_labels((ec.band_near, ec.band_far)),
        "methods": results,
        "extrinsics": extrinsics_section(rig, frame_ids, gt_poses, ref, ex),
    }
    if sweep_runs:
        swept = list(range(0, len(frame_ids), ec.depth_cut_every))
        spark = {k: _nan_mean([per["spark"][k][j] for j in swept]) for k in SURFACE_KEYS} if "spark" in per and surf is not None else None
        out["depth_cut_sweep"] = depth_cut_summary(families, depth_cuts, per_cut, spark)
        out["depth_cut_sweep"]["frames"] = [frame_ids[j] for j in swept]
    if ablate:
        out["ablation"] = ablation(root, cfg, frames, frame_ids, gt_poses, ref, progress)
    if sweep_cams:
        out["sweep"] = sweep(root, cfg, methods, poses_at, ids, sweep_cams, frames, device, progress)
    return out


def depth_cut_summary(families: list[str], cuts: list, per_cut: dict, spark: dict | None) -> dict:
    """Per baseline family: the swept rows (frame means, pooled bands) and its fair points (metrics/depthcut.py)
    against `spark` (SPARK's SURFACE_KEYS means over the same frames)."""
    keys = [tau_key(t) for t in FSCORE_TAUS]
    out = {"cuts": [cut_label(c) for c in cuts], "taus": keys, "families": {}}
    if spark is not None:
        out["spark"] = spark
    for f in families:
        rows = []
        for c in cuts:
            rec = per_cut[(f, c)]
            rows.append({"cut": c, "cut_label": cut_label(c), "points_per_frame": float(np.mean(rec["points"])), **summarize_surface(rec)})
        out["families"][f] = {"rows": rows, **fair_points(rows, spark, keys)}
    return out


def _series(ex: Extrinsics, frame_ids: list[int], ids: list[str]) -> np.ndarray:
    return np.stack([ex.at(t, ids) for t in frame_ids])


def score_extrinsics(ex: Extrinsics, frame_ids: list[int], gt, ids: list[str], ref: int) -> dict:
    """extrinsic_errors over the cameras `ex` has (a calibration may give up on some: listed as missing)."""
    have = [k for k, c in enumerate(ids) if c in ex.cam_ids]
    if ref not in have:
        return {"missing_cameras": [c for c in ids if c not in ex.cam_ids], "error": f"reference camera {ids[ref]} not estimated"}
    sub = [ids[k] for k in have]
    r = extrinsic_errors(_series(ex, frame_ids, sub), None if gt is None else gt[:, have], sub, have.index(ref))
    r["missing_cameras"] = [c for c in ids if c not in ex.cam_ids]
    return r


def extrinsics_section(rig: RigSpec, frame_ids: list[int], gt_poses, ref: int, ex: Extrinsics | None) -> dict:
    """Errors of the rig.yaml prior and of the --extrinsics file over the evaluated frames (Table I)."""
    ids = rig.ids
    gt = gt_poses[frame_ids] if gt_poses is not None else None
    out = {}
    if all(c.T_world_cam is not None for c in rig.cameras):
        prior = np.stack([c.T_world_cam for c in rig.cameras])
        out["rig.yaml"] = extrinsic_errors(np.repeat(prior[None], len(frame_ids), 0), gt, ids, ref)
    if ex is not None:
        out["extrinsics file"] = score_extrinsics(ex, frame_ids, gt, ids, ref)
    return out


def ablation(root: Path, cfg: SparkConfig, frames: str | None, frame_ids: list[int], gt_poses, ref: int, progress: bool) -> dict:
    """Calibrate with each variant of the loss (paper Table II) and score the extrinsics."""
    out = {}
    gt = gt_poses[frame_ids] if gt_poses is not None else None
    for variant, label in ABLATION.items():
        reader = RigReader(root, frames=parse_frames(frames), threads=cfg.reader.threads)
        t0 = time.perf_counter()
        ex = calibrate(reader, cfg.calib, online=cfg.eval.ablate_online, variant=variant, progress=progress)
        r = score_extrinsics(ex, frame_ids, gt, reader.rig.ids, ref)
        r["variant"] = variant
        r["events"] = ex.report.get("events", [])
        r["seconds"] = time.perf_counter() - t0
        out[label] = r
    return out


def sweep(root: Path, cfg: SparkConfig, methods: list[str], poses_at, ids: list[str], counts: list[int], frames, device: str, progress: bool) -> dict:
    """FPS of each method with the first n of the evaluated cameras `ids` (paper Tables VI/VII)."""
    n_all = len(ids)
    runnable = list(methods)  # spark runs live here even with --fused: this is timing only
    out = {"cams": [], "skipped": [c for c in counts if c > n_all], "methods": {m: [] for m in runnable}}
    if out["skipped"]:
        notice(f"--sweep-cams: {', '.join(map(str, out['skipped']))} dropped: {root} has {n_all} evaluated cameras")
    todo = [c for c in counts if c <= n_all]
    n_frames = min(len(RigReader(root, frames=parse_frames(frames))), max(1, cfg.eval.sweep_frames))
    out["frames"] = n_frames
    bar = tqdm(total=len(todo) * len(runnable) * n_frames, desc="fps sweep", unit="run", disable=not progress)
    for n in todo:
        reader = RigReader(root, cams=ids[:n], frames=parse_frames(frames), threads=cfg.reader.threads)
        cols = list(range(n))
        out["cams"].append(n)
        for m in runnable:
            run = make_method(m, cfg, reader.cameras, device)
            timer = FrameTimer()
            for _ in range(cfg.eval.warmup):  # not timed
                run(reader[0], poses_at(reader.indices[0])[cols])
            for i in range(n_frames):
                with stopwatch() as sw_read:
                    frame = reader[i]
                poses = poses_at(frame.index)[cols]
                with stopwatch(device) as sw:
                    run(frame, poses)
                timer.add(sw_read.s, sw.s)
                bar.update(1)
            out["methods"][m].append({"cams": n, **timer.summary()})
    bar.close()
    return out


def evaluate(
    rigs: list[str | Path],
    cfg: SparkConfig,
    out: str | Path,
    methods: str | None = None,
    fused: str | Path | None = None,
    extrinsics: str | Path | None = None,
    ablate: bool = False,
    sweep_cams: str | None = None,
    frames: str | None = None,
    progress: bool = True,
    sweep_depth_cut: str | None = None,
    engine=None,
) -> dict:
    """Evaluate one or more rigs and write DIR/report.json, DIR/report.md and DIR/*.png. Returns the report.
    engine: where the per-frame scoring runs (None: this process; spark_cli.engine.make_engine)."""
    rigs = [Path(r) for r in rigs]
    if not rigs:
        raise SparkError("no rig given")
    if len(rigs) > 1 and (fused is not None or extrinsics is not None):
        raise SparkError("--fused and --extrinsics belong to one rig: evaluate one rig at a time with them")
    names = parse_methods(methods or cfg.eval.methods)
    ec = cfg.eval
    if ec.depth_cut < 0 or ec.tsdf_min_views < 1 or ec.depth_cut_every < 1 or not 0 < ec.band_near < ec.band_far:
        raise SparkError(f"eval: need depth_cut >= 0 (0 = none), tsdf_min_views >= 1, depth_cut_every >= 1, 0 < band_near < band_far; "
                         f"got {ec.depth_cut}, {ec.tsdf_min_views}, {ec.depth_cut_every}, {ec.band_near}, {ec.band_far}")
    counts = parse_counts(sweep_cams)
    cuts = parse_cuts(cfg.eval.depth_cuts if sweep_depth_cut in ("", "default") else sweep_depth_cut) if sweep_depth_cut is not None else None
    if cuts and all(n in SPARK_METHODS for n in names):
        raise SparkError("--sweep-depth-cut sweeps the baselines: add raw, raw-cut, open3d-naive or open3d-tsdf to --methods")
    fused = Path(fused) if fused is not None else None
    if fused is not None and not fused.is_dir():
        raise SparkError("--fused directory not found", fused)
    if fused is not None and "spark" not in names:
        names = ["spark", *names]
    report = {
        "spark_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(cfg.fuse.device),
        "config": {"eval": asdict(cfg.eval), "fuse": asdict(cfg.fuse), "calib": asdict(cfg.calib)},
        "methods": names,
        "units": {"e_geom_mm2": "mm^2", "e_geom_rms_mm": "mm", "e_temp_mm2": "mm^2", "acc_median_mm": "mm", "acc_mean_mm": "mm", "completeness": "fraction", "outlier_rate": "fraction", **{f"{x}_{tau_key(t)}": "fraction" for t in FSCORE_TAUS for x in "prf"}, "bands": "range = depth (m) in the nearest camera that measured the point; P/R/F and shares as fractions", "fps_compute": "frames/s", "fps_end_to_end": "frames/s", "rot_deg": "deg", "trans_mm": "mm"},
        "rigs": [evaluate_rig(r, cfg, names, fused, None if extrinsics is None else Path(extrinsics), ablate, counts, frames, progress, cuts, engine) for r in rigs],
    }
    if engine is not None:
        report["engine"] = engine.describe()
    report = clean_json(report)
    write_report(report, Path(out))
    return report
