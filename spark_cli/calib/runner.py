"""`calibrate`: the whole GMAC pipeline (prior, joint refinement, online filter, failure checks) on a rig.

World frame of the result: the reference camera's frame (T_ref = I) -- unless rig.yaml has T_world_cam for
the reference camera, in which case the solution is anchored there (T_world_cam = T_rig_ref @ T_ref_cam),
so the output lives in the rig's world and stays comparable with rig.yaml and ground truth. Only relative
poses are estimated; the anchor itself is taken on trust.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spark_cli.calib import dense
from spark_cli.calib import priors as P
from spark_cli.calib.online import OnlineCalibrator
from spark_cli.calib.refine import refine_static
from spark_cli.calib.solver import Problem, information
from spark_cli.config import CalibConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.io.extrinsics import Extrinsics
from spark_cli.rig.reader import RigReader

VARIANTS = ("prior", "no_geo", "no_temp", "full")
PRIORS = ("auto", "features", "geometric", "file", "rig")


def _spread(n_total: int, n: int) -> list[int]:
    return sorted(set(np.linspace(0, n_total - 1, max(1, min(n, n_total))).round().astype(int).tolist()))


def _choose_prior(kind: str, frames, ref: int, cams: list[int], cfg: CalibConfig, registered: bool, prior_file: str | None, notes: list[str]) -> P.Prior:
    n = len(frames[0].cameras)
    if kind == "rig":
        pr = P.rig_prior(frames, ref)
        if registered:
            return _check_rig_prior(pr, frames, ref, cams, cfg, notes)
        return pr
    if kind == "file":
        if not prior_file:
            raise SparkError("--prior file needs --prior-file FILE (npz/json with 'extrinsic')")
        # RANSAC-inlier keypoint matches (lifted by metric depth) give the scale and feed L_geo.
        inl = P.feature_edges(P.feature_matches(frames, cams, cfg), cfg)[1] if registered else None
        pr = P.file_prior(prior_file, frames, ref, cams, cfg, inl)
        pr.matches = inl or []
        return pr
    if kind == "geometric":
        pr = _geometric(frames[0], n, ref, cams, [], ordered_pairs_unique(cams), cfg, registered)
        notes.append("prior: geometric (depth-only FPFH + RANSAC + ICP)")
        return pr
    if kind == "features" or (kind == "auto" and registered):
        matches = P.feature_matches(frames, cams, cfg)
        edges, inl = P.feature_edges(matches, cfg)
        pr = P.from_edges(n, ref, edges, cams)
        pr.matches = inl
        if kind == "auto":
            loose = [k for k in cams if pr.poses[k] is None]
            if loose:
                # Matching too weak for some cameras: add depth-only edges for pairs involving them.
                pr2 = _geometric(frames[0], n, ref, cams, edges, [(i, j) for i, j in ordered_pairs_unique(cams) if i in loose or j in loose],
                                 cfg, registered)
                pr2.matches = inl
                notes.append(f"prior: auto -> features; geometric fallback for {len(loose)} camera(s) whose keypoint matches were too weak")
                return _rig_fallback(pr2, frames, ref, loose, cfg, notes)
            notes.append("prior: auto -> features (keypoints lifted by registered depth)")
        else:
            notes.append("prior: features")
        return pr
    if kind == "auto":
        notes.append("prior: auto -> geometric (color is not registered to depth)")
        return _geometric(frames[0], n, ref, cams, [], ordered_pairs_unique(cams), cfg, registered)
    raise SparkError(f"unknown prior {kind!r} (choose from {', '.join(PRIORS)})")


def _rig_fallback(pr: P.Prior, frames, ref: int, loose: list[int], cfg: CalibConfig, notes: list[str]) -> P.Prior:
    """auto, for the cameras the keypoints could not place: where rig.yaml has poses, a depth-only result far
    from rig.yaml (> max_reinit_deg) does not silently replace it, and a camera nothing placed starts from
    rig.yaml. Either way the refined pose must still pass the dense and photometric checks."""
    cams = frames[0].cameras
    if cams[ref].T_world_cam is None:
        return pr
    rig = P.rig_prior(frames, ref)
    used = []
    for k in loose:
        if rig.poses[k] is None:
            continue
        if pr.poses[k] is not None:
            deg = se3.pose_error(pr.poses[k], rig.poses[k])[0]
            if deg <= cfg.max_reinit_deg:
                continue
            notes.append(f"prior: the depth-only pose of {cams[k].id} is {deg:.0f} deg from rig.yaml (> {cfg.max_reinit_deg:g}): rig.yaml kept")
        pr.poses[k], pr.covs[k], pr.source[k] = rig.poses[k], rig.covs[k], "rig"
        pr.reasons.pop(k, None)
        used.append(cams[k].id)
    if used:
        notes.append(f"prior: rig.yaml poses for {', '.join(used)} (neither keypoints nor an unambiguous depth-only match placed them)")
    return pr


def _geometric(frame, n: int, ref: int, cams: list[int], edges: list, pairs: list, cfg: CalibConfig, registered: bool) -> P.Prior:
    """Prior from `edges` plus depth-only edges of `pairs`; a camera left unplaced because its registrations were
    symmetric / ambiguous gets that as its failure reason (instead of a wrongly placed pose)."""
    rejected: dict = {}
    pr = P.from_edges(n, ref, edges + P.geometric_edges(frame, cams, pairs, cfg, photo=registered, rejected=rejected), cams)
    for k in cams:
        if pr.poses[k] is None:
            why = [f"{frame.cameras[j if i == k else i].id}: {r}" for (i, j), r in rejected.items() if k in (i, j)]
            if why:
                pr.reasons[k] = "no unambiguous registration to a placed camera (" + "; ".join(why) + ")"
    return pr


def _agreement(frame, poses: list, cams: list[int], cfg: CalibConfig) -> float:
    """Mean two-way depth agreement (within 3 cm) over camera pairs placed by `poses`."""
    placed = [k for k in cams if poses[k] is not None]
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    for k in placed:
        T[k] = poses[k]
    views = dense.prepare(frame.depth, frame.K, 500, np.random.default_rng(cfg.seed), device=dense.resolve_device(cfg.device))
    c = dense.consistency(views, T, [(i, j) for i in placed for j in placed if i != j], 0.03)
    return float(np.nanmean(c)) if np.isfinite(c).any() else 0.0


def _check_rig_prior(pr: P.Prior, frames, ref: int, cams: list[int], cfg: CalibConfig, notes: list[str]) -> P.Prior:
    """An outdated rig.yaml is the pain this command exists for: check it against the depth and, where the
    keypoint prior (from nothing) explains the data clearly better, start from that instead (and say so)."""
    fe = P.feature_edges(P.feature_matches(frames, cams, cfg), cfg)
    feat = P.from_edges(len(pr.poses), ref, fe[0], cams)
    a_rig = _agreement(frames[0], pr.poses, cams, cfg)
    # A keypoint pose far from rig.yaml (> max_reinit_deg) is not taken over silently: rig.yaml stays for it.
    far = [k for k in range(len(pr.poses)) if feat.poses[k] is not None and pr.poses[k] is not None
           and se3.pose_error(feat.poses[k], pr.poses[k])[0] > cfg.max_reinit_deg]
    for k in far:
        deg = se3.pose_error(feat.poses[k], pr.poses[k])[0]
        feat.poses[k] = None
        notes.append(f"prior: keypoint pose of {frames[0].cameras[k].id} is {deg:.0f} deg from rig.yaml (> {cfg.max_reinit_deg:g}): kept rig.yaml for it")
    mixed = [feat.poses[k] if feat.poses[k] is not None else pr.poses[k] for k in range(len(pr.poses))]
    a_feat = _agreement(frames[0], mixed, cams, cfg)
    if a_feat > a_rig + 0.05:
        notes.append(f"prior: rig.yaml poses disagree with the depth (agreement {a_rig:.2f}, keypoint prior {a_feat:.2f}): "
                     "started from the keypoint prior, rig.yaml only where it could not place a camera")
        src = ["features" if feat.poses[k] is not None else pr.source[k] for k in range(len(pr.poses))]
        src[ref] = "reference"
        covs = [feat.covs[k] if feat.poses[k] is not None else pr.covs[k] for k in range(len(pr.poses))]
        return P.Prior(mixed, covs, src, matches=fe[1], edges=fe[0], reasons=pr.reasons)
    notes.append(f"prior: rig.yaml (depth agreement {a_rig:.2f}; keypoint prior {a_feat:.2f})")
    pr.matches = fe[1]
    return pr


def ordered_pairs_unique(cams: list[int]) -> list[tuple[int, int]]:
    return [(i, j) for a, i in enumerate(cams) for j in cams[a + 1 :]]


def calibrate(reader: RigReader, cfg: CalibConfig, online: bool = False, variant: str = "full", progress: bool = True,
              prior_file: str | None = None) -> Extrinsics:
    """Extrinsics of every camera of `reader` (see module doc for the world frame); report in .report."""
    import torch

    # The per-pair tensors are small: intra-op threads cost more in start-up than they save (measured 20x on
    # the shared 2-core machine), so torch runs single-threaded here and is restored afterwards.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _calibrate(reader, cfg, online, variant, progress, prior_file)
    finally:
        torch.set_num_threads(threads)


def _calibrate(reader: RigReader, cfg: CalibConfig, online: bool, variant: str, progress: bool, prior_file: str | None) -> Extrinsics:
    if variant not in VARIANTS:
        raise SparkError(f"unknown variant {variant!r} (choose from {', '.join(VARIANTS)})")
    if len(reader) == 0:
        raise SparkError("no frames selected", reader.root)
    rig = reader.rig
    ids = rig.ids
    n = len(ids)
    if n < 2:
        raise SparkError("calibration needs at least two cameras", reader.root / "rig.yaml")
    if cfg.ref and cfg.ref not in ids:
        raise SparkError(f"reference camera '{cfg.ref}' not in the rig ({', '.join(ids)})", reader.root / "rig.yaml")
    ref = ids.index(cfg.ref) if cfg.ref else 0
    timing = {}
    t_start = time.perf_counter()

    # Frames for the static prior and refinement: spread over the range offline; the first ones online.
    pos = list(range(min(cfg.frames, len(reader)))) if online else _spread(len(reader), cfg.frames)
    bar = tqdm(total=len(pos), desc="calibrate: read", unit="frame", disable=not progress, leave=False)
    frames = []
    for p in pos:
        frames.append(reader[p])
        bar.update(1)
    bar.close()
    timing["read_s"] = time.perf_counter() - t_start

    failed: dict[int, str] = {}
    for k in range(n):
        frac = np.mean([float((f.depth[k] > 0).mean()) for f in frames])
        if frac < cfg.min_valid_depth:
            failed[k] = f"no valid depth ({100 * frac:.1f}% of pixels, need {100 * cfg.min_valid_depth:.0f}%)"
    if ref in failed:
        raise SparkError(f"reference camera {ids[ref]} has no valid depth: choose another with --ref", reader.root)
    cams = [k for k in range(n) if k not in failed]

    notes: list[str] = []
    kind = cfg.prior
    t0 = time.perf_counter()
    prior = _choose_prior(kind, frames, ref, cams, cfg, rig.color_registered, prior_file, notes)
    notes.extend(prior.notes)
    timing["prior_s"] = time.perf_counter() - t0
    for k in cams:
        if prior.poses[k] is None:
            failed[k] = prior.reasons.get(k, "the prior could not place it")
    active = [k for k in cams if k not in failed]
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in active:
        T[k] = prior.poses[k]
    prior_poses = T.copy()

    t0 = time.perf_counter()
    dense_frames = frames[: max(1, cfg.dense_frames)] if online else [frames[i] for i in _spread(len(frames), cfg.dense_frames)]
    # rig.yaml poses are several degrees / centimetres off: more, slower-shrinking gate rounds and more samples
    # (4-camera ring: 0.28-0.47 deg with 5 rounds / 1500 samples; 0.02-0.07 deg with 20 / 2000 over 3 seeds).
    rcfg = dataclasses.replace(cfg, outer_iters=cfg.rig_outer_iters, dense_samples=cfg.rig_dense_samples) \
        if any(prior.source[k] == "rig" for k in active) else cfg
    T, stats, bad, assoc = refine_static(dense_frames, T, active, ref, prior_poses, prior.covs, prior.matches, rcfg, variant,
                                         photo=rig.color_registered)
    failed.update(bad)
    active = [k for k in active if k not in failed]
    timing["refine_s"] = time.perf_counter() - t0

    frames_out, series, events = None, None, []
    if online:
        t0 = time.perf_counter()
        free = [k for k in active if k != ref]
        H0 = information(Problem(T, free, frames[0].K, None, assoc, lam=1.0, robust_k=cfg.robust_k)) if free else np.zeros((n, 6, 6))
        # Per frame only depth is decoded (8 color images per frame cost as much CPU as the step itself on this
        # 2-core machine); a frame's colors are read only when a moved camera needs a fresh prior.
        pos_of = {t: p for p, t in enumerate(reader.indices)}
        oc = OnlineCalibrator(T, active, ref, prior_poses, prior.covs, H0, cfg, variant, rig.color_registered, ids,
                              with_color=lambda fr: fr if fr.color[0] is not None else reader[pos_of[fr.index]])
        depth_only = copy.copy(reader)
        depth_only.load_color = False
        out, steps = [], []
        stream = depth_only.stream(prefetch=cfg.online_prefetch) if cfg.online_prefetch > 0 else (depth_only[p] for p in range(len(reader)))
        for fr in tqdm(stream, total=len(reader), desc="calibrate: online", unit="frame", disable=not progress):
            ts = time.perf_counter()
            out.append(oc.step(fr))
            steps.append(time.perf_counter() - ts)
        step_s = sum(steps)
        series = np.stack(out)
        frames_out = list(reader.indices)
        T = series[-1]
        events = oc.events
        timing["online_s"] = time.perf_counter() - t0
        # Per-frame refinement only (image decoding, prefetched by the reader, is the rest of online_s).
        timing["online_ms_per_frame"] = 1000 * step_s / len(reader)
        timing["online_median_ms"] = 1000 * float(np.median(steps))  # a typical frame (re-initializations excluded)
        moved_at = {e["frame"] for e in oc.events if e["event"] == "moved"}
        reinit = [s for t, s in zip(frames_out, steps) if t in moved_at]
        if reinit:  # frames where a camera moved: fresh prior (keypoints or depth-only) and a full solve
            timing["online_reinit_ms"] = 1000 * float(np.mean(reinit))
    timing["total_s"] = time.perf_counter() - t_start

    # World: the reference camera's frame, or rig.yaml's world anchored at the reference camera's pose.
    anchor = rig.cameras[ref].T_world_cam
    A = np.eye(4) if anchor is None else anchor
    keep = [k for k in range(n) if k not in failed]
    poses = A[None] @ T[keep]
    ser = None if series is None else A[None, None] @ series[:, keep]
    for k, reason in sorted(failed.items()):
        events.append({"frame": None, "camera": ids[k], "event": "failed", "detail": f"camera {ids[k]} not calibrated: {reason}"})
    cams_rep = {}
    for k in keep:
        s = stats.get(k)
        row = {"prior": prior.source[k] or "", "residual_mm": None, "rms_mm": None, "inliers": 0, "matches": 0,
               "sigma_rot_deg": 0.0, "sigma_t_mm": 0.0}
        if s is not None:
            row.update(residual_mm=s.residual_mm, rms_mm=s.rms_mm, inliers=s.inliers, matches=s.matches,
                       sigma_rot_deg=0.0 if k == ref else s.sigma_rot_deg, sigma_t_mm=0.0 if k == ref else s.sigma_t_mm)
        cams_rep[ids[k]] = row
    report = {
        "reference": ids[ref],
        "world": "rig.yaml world, anchored at the reference camera's rig.yaml pose" if anchor is not None else "reference camera frame (T_ref = I)",
        "prior": kind,
        "variant": variant,
        "online": bool(online),
        "frames_used": [int(f.index) for f in frames],
        "cameras": cams_rep,
        "events": events,
        "failed": {ids[k]: r for k, r in failed.items()},
        "notes": notes,
        "timing": timing,
    }
    return Extrinsics([ids[k] for k in keep], poses, frames_out, ser, report)


def format_report(ex: Extrinsics) -> str:
    """The report as a table (one row per camera), then events and failures."""
    rep = ex.report
    lines = [f"reference {rep['reference']}   world: {rep['world']}   prior: {rep['prior']}   variant: {rep['variant']}"
             + ("   online" if rep.get("online") else "")]
    lines += [f"  {n}" for n in rep.get("notes", [])]
    lines.append(f"{'camera':<10}{'prior':<12}{'residual mm':>12}{'rms mm':>9}{'inliers':>9}{'matches':>9}{'sigma deg':>11}{'sigma mm':>10}")
    fmt = lambda v, spec: "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)
    for cid, r in rep["cameras"].items():
        lines.append(f"{cid:<10}{r['prior']:<12}{fmt(r['residual_mm'], '12.2f')}{fmt(r['rms_mm'], '9.2f')}{r['inliers']:>9d}{r['matches']:>9d}"
                     f"{fmt(r['sigma_rot_deg'], '11.3f')}{fmt(r['sigma_t_mm'], '10.2f')}")
    for e in rep.get("events", []):
        lines.append(f"event: {e['detail']}")
    if "reference_check" in rep:
        rc = rep["reference_check"]
        lines.append(f"COLMAP reference: {rc.get('summary', '')}")
        for cid, d in rc.get("cameras", {}).items():
            lines.append(f"  {cid:<10} rotation {d['rot_deg']:.3f} deg  translation {d['trans_mm']:.1f} mm")
    t = rep.get("timing", {})
    if t:
        lines.append("time: " + ", ".join(f"{k[:-2] if k.endswith('_s') else k} {v:.2f}{'s' if k.endswith('_s') else ''}" for k, v in t.items()))
    return "\n".join(lines)


def calibrate_rig(rig: str | Path, cfg: CalibConfig, cams=None, frames: str | None = None, online: bool = False, prior_file: str | None = None,
                  reference: str | None = None, out: str | Path | None = None, export_colmap: str | Path | None = None,
                  export_log: str | Path | None = None, threads: int = 4, progress: bool = True) -> tuple[Extrinsics, Path]:
    """What `spark calibrate` does: calibrate, optionally check against COLMAP, write the extrinsics and exports.

    Exits with SparkError unless the reference and at least one more camera were calibrated.
    """
    from spark_cli.io.colmap import write_colmap_text
    from spark_cli.io.extrinsics import save_extrinsics
    from spark_cli.io.trajectory import write_log
    from spark_cli.rig.reader import parse_frames

    rig = Path(rig)
    reader = RigReader(rig, cams=cams, frames=parse_frames(frames), threads=threads)
    ex = calibrate(reader, cfg, online=online, progress=progress, prior_file=prior_file)
    if len(ex.cam_ids) < 2:
        raise SparkError(f"only the reference camera could be calibrated; failed: {'; '.join(f'{c}: {r}' for c, r in ex.report['failed'].items())}", rig)
    if reference:
        if reference != "colmap":
            raise SparkError(f"--reference must be 'colmap', got {reference!r}")
        from spark_cli.calib.colmap_ref import colmap_check

        ex.report["reference_check"] = colmap_check(reader, ex, cfg, progress=progress)
    out = Path(out) if out else rig / "calib" / "extrinsics.json"
    save_extrinsics(ex, out)
    cams_by_id = {c.id: c for c in reader.cameras}
    if export_colmap:
        write_colmap_text(export_colmap, [cams_by_id[c] for c in ex.cam_ids], ex.poses)
    if export_log:
        # One entry per calibrated camera, in the order of the extrinsics file; ids are those positions.
        write_log(export_log, ex.poses)
    return ex, out
