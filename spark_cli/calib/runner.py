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

from spark_cli.calib import priors as P
from spark_cli.calib import verify
from spark_cli.calib.place import Placer, place
from spark_cli.calib.online import OnlineCalibrator
from spark_cli.calib.refine import refine_static
from spark_cli.calib.solver import Problem, information
from spark_cli.config import CalibConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.io.extrinsics import Extrinsics
from spark_cli.rig.reader import RigReader, on_one_grid

VARIANTS = ("prior", "no_geo", "no_temp", "full")
PRIORS = ("auto", "features", "geometric", "file", "rig")


def _spread(n_total: int, n: int) -> list[int]:
    return sorted(set(np.linspace(0, n_total - 1, max(1, min(n, n_total))).round().astype(int).tolist()))


def start(frames, ref: int, cams: list[int], cfg: CalibConfig, registered: bool, prior_file: str | None, notes: list[str],
          motion: list | None = None) -> P.Prior:
    """The start of a calibration (shared with the live tracker): candidates from the priors of cfg.prior, each
    camera placed only where the verification accepts one (calib/place.py); the rest carry a reason.

    Candidates per prior: rig -- rig.yaml; file -- the prior file's poses (scaled to metric); features --
    keypoint edges; geometric -- depth-only registrations; auto -- rig.yaml where it has poses, keypoints with
    registered color, depth-only registrations for the cameras those did not place. rig / file fall back to
    keypoints and depth when their pose is rejected (so a wrong rig.yaml entry is reported, and replaced only by
    a pose the depth verifies)."""
    kind = cfg.prior
    if kind not in PRIORS:
        raise SparkError(f"unknown prior {kind!r} (choose from {', '.join(PRIORS)})")
    n = len(frames[0].cameras)
    has_rig = frames[0].cameras[ref].T_world_cam is not None
    fixed_src = {"rig": "rig", "file": "file"}.get(kind, "rig" if kind == "auto" and has_rig else None)
    use_features = registered and kind != "geometric"
    edges, inl = P.feature_edges(P.feature_matches(frames, cams, cfg), cfg) if use_features else ([], [])
    fixed: dict[int, list[verify.Candidate]] = {}
    extra = []
    if fixed_src == "file":
        if not prior_file:
            raise SparkError("--prior file needs --prior-file FILE (npz/json with 'extrinsic')")
        fp = P.file_prior(prior_file, frames, ref, cams, cfg, inl or None)
        extra, src_poses = fp.notes, fp.poses
    elif fixed_src == "rig":
        src_poses = P.rig_prior(frames, ref).poses
    else:
        src_poses = [None] * n
    for k in cams:
        if k != ref and src_poses[k] is not None:
            fixed[k] = [verify.Candidate(src_poses[k], fixed_src)]
    depth = {"features": "never", "geometric": "always"}.get(kind, "fallback")
    placer = Placer([f.depth for f in frames + list(motion or [])], frames[0].K, cfg)  # motion: depth-only frames (people)
    pl = place(placer, ref, cams, cfg, fixed, edges, depth)
    ids = [c.id for c in frames[0].cameras]
    src = [None] * n
    src[ref] = "reference"
    for k in pl.placed:
        if k != ref:
            src[k] = _source_name(pl.decisions[k].source)
    won = {}
    for k in pl.placed:
        if k != ref:
            won.setdefault(src[k], []).append(ids[k])
    notes.append(f"prior: {kind}; placed by verified candidates: " + ", ".join(f"{s} ({', '.join(c)})" for s, c in won.items())
                 + f"; {pl.depth_pairs} depth-only pair registration(s)")
    if fixed_src:
        def own(k):  # the fixed candidate of camera k as scored
            return next((c for c in pl.decisions[k].candidates if c.source == fixed_src), None)

        lost = [k for k in fixed if k in pl.decisions and own(k) is not None and not own(k).score.passed]
        for k in lost:
            why = own(k).score.reason
            what = f"placed from {src[k]} instead" if k in pl.placed else "not placed"
            notes.append(f"prior: the {fixed_src} pose of {ids[k]} was rejected by the verification ({why}): {what}")
        for k in fixed:
            c = pl.decisions[k].candidates[0] if k in pl.placed and src[k] == fixed_src else None
            if c is not None and c.T0 is not None and verify.distinct(c.T, c.T0, cfg):
                deg, dist = se3.pose_error(c.T, c.T0)
                notes.append(f"prior: the {fixed_src} pose of {ids[k]} was {deg:.1f} deg / {dist:.2f} m off: corrected by ICP to a pose the depth verifies")
        used = [ids[k] for k in fixed if k in pl.placed and src[k] == fixed_src]
        if used:
            notes.append(f"prior: {fixed_src} poses for {', '.join(used)} (verified against the depth, then refined)")
    poses = [pl.T[k].copy() if (k in pl.placed) else None for k in range(n)]
    covs = [np.zeros((6, 6)) if p is not None else None for p in poses]
    pr = P.Prior(poses, covs, src, matches=inl, edges=edges, notes=extra, reasons=dict(pl.reasons))
    pr.decisions, pr.guess = pl.decisions, pl.guess
    return pr


def _source_name(s: str) -> str:
    return "geometric" if s.startswith("depth:") else s


def ordered_pairs_unique(cams: list[int]) -> list[tuple[int, int]]:
    return [(i, j) for a, i in enumerate(cams) for j in cams[a + 1 :]]


@dataclasses.dataclass
class Start:
    """What a calibration starts its online filter (or its report) from; poses in the reference frame."""

    T: np.ndarray  # (N,4,4) refined poses (identity where failed)
    active: list[int]  # calibrated cameras
    failed: dict[int, str]  # camera -> reason
    guess: dict[int, np.ndarray]  # failed camera -> best-guess pose (where one exists)
    prior: P.Prior
    prior_poses: np.ndarray
    stats: dict
    assoc: object
    notes: list[str]
    timing: dict
    checks: dict  # camera -> final verify.Score at the refined pose
    uncertain: dict = dataclasses.field(default_factory=dict)  # placed camera -> why its accuracy is not supported


def initial(frames, ref: int, cfg: CalibConfig, registered: bool, prior_file: str | None = None, variant: str = "full",
            online: bool = False, start_poses: np.ndarray | None = None, start_source: str = "", root=None, motion: list | None = None) -> Start:
    """Depth check, verified placement (`start`, or the given `start_poses` -- verified the same way), the joint
    refinement and a final verification of every refined pose (a camera it rejects is failed, with its pose kept
    as the best guess). Shared by `calibrate` and the live tracker."""
    frames, motion = [on_one_grid(f) for f in frames], [on_one_grid(f) for f in motion or []]  # mixed sensors: one image grid
    n = len(frames[0].cameras)
    ids = [c.id for c in frames[0].cameras]
    timing = {}
    failed: dict[int, str] = {}
    for k in range(n):
        frac = np.mean([float((f.depth[k] > 0).mean()) for f in frames])
        if frac < cfg.min_valid_depth:
            failed[k] = f"no valid depth ({100 * frac:.1f}% of pixels, need {100 * cfg.min_valid_depth:.0f}%)"
    if ref in failed:
        raise SparkError(f"reference camera {ids[ref]} has no valid depth: choose another with --ref (calib.ref)", root)
    cams = [k for k in range(n) if k not in failed]
    notes: list[str] = []
    t0 = time.perf_counter()
    if start_poses is None:
        prior = start(frames, ref, cams, cfg, registered, prior_file, notes, motion)
    else:  # poses from a file (live --extrinsics): candidates like rig.yaml's, verified, no fallback
        rel = se3.inverse(start_poses[ref])[None] @ start_poses
        placer = Placer([f.depth for f in frames], frames[0].K, cfg)
        pl = place(placer, ref, cams, cfg, {k: [verify.Candidate(rel[k], "file")] for k in cams if k != ref}, [], "never")
        poses = [pl.T[k].copy() if k in pl.placed else None for k in range(n)]
        prior = P.Prior(poses, [None if p is None else np.zeros((6, 6)) for p in poses],
                        ["reference" if k == ref else ("file" if poses[k] is not None else None) for k in range(n)], reasons=pl.reasons)
        prior.decisions, prior.guess = pl.decisions, pl.guess
        notes.append(f"start: poses from {start_source}, verified, refined at the final gate ({100 * cfg.dense_dist_end:g} cm)")
    notes.extend(prior.notes)
    timing["prior_s"] = time.perf_counter() - t0
    guess = dict(prior.guess)
    for k in cams:
        if prior.poses[k] is None:
            failed[k] = prior.reasons.get(k, "the prior could not place it")
    active = [k for k in cams if k not in failed]
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in active:
        T[k] = prior.poses[k]
    prior_poses = T.copy()

    t0 = time.perf_counter()
    if online:
        dense_frames = frames[: max(1, cfg.dense_frames)]
    else:  # the colour frames, then depth-only ones: more positions of the people, which pin what plain walls leave
        dense_frames = [frames[i] for i in _spread(len(frames), cfg.dense_frames)]
    n_colour = len(dense_frames)
    # Depth-only frames (offline: `motion`) only where the placement needed the people or the planes: where keypoints
    # and depth placed every camera they changed nothing measurable (textured sweep: same successes, 0.69 vs 0.70 mm
    # median) for +6 s CPU.
    slides = any(s and ("people" in s or "planes" in s) for s in (prior.source[k] for k in active))
    if motion and slides and cfg.dense_frames > n_colour:
        dense_frames += [motion[i] for i in _spread(len(motion), cfg.dense_frames - n_colour)]
    if start_poses is not None:  # a calibrated start: only the last gate
        rcfg = dataclasses.replace(cfg, outer_iters=1)
    elif any(prior.source[k] in ("rig", "file") for k in active):
        # rig.yaml poses are several degrees / centimetres off: more, slower-shrinking gate rounds and more samples
        # (4-camera ring: 0.28-0.47 deg with 5 rounds / 1500 samples; 0.02-0.07 deg with 20 / 2000 over 3 seeds).
        rcfg = dataclasses.replace(cfg, outer_iters=cfg.rig_outer_iters, dense_samples=cfg.rig_dense_samples)
    else:
        rcfg = cfg
    prepared: dict = {}  # the dense frames' depth views, for resolve_ties' solves over the same frames
    T, stats, bad, assoc = refine_static(dense_frames, T, active, ref, prior_poses, prior.covs, prior.matches, rcfg, variant,
                                         photo=registered, prepared=prepared)
    for k in bad:
        guess[k] = T[k].copy()
    failed.update(bad)
    active = [k for k in active if k not in failed]
    if variant != "prior":
        for k, (Tk, sk, why) in resolve_ties(dense_frames, T, active, ref, failed, prior, rcfg, variant, registered, prepared).items():
            T[k], stats[k], prior_poses[k] = Tk, sk, Tk
            prior.source[k] = _source_name(prior.decisions[k].source)
            del failed[k]
            guess.pop(k, None)
            active.append(k)
            notes.append(f"{ids[k]}: {why}")
    timing["refine_s"] = time.perf_counter() - t0
    # Final verification of each refined pose against all other calibrated cameras (the refinement may have
    # pulled a camera somewhere the depth does not support; a group of cameras cannot vouch for a wrong one
    # unless its own depth agrees).
    t0 = time.perf_counter()
    checks, contra = {}, {}
    if variant != "prior" and len(active) > 1:
        views = verify.prepare([f.depth for f in frames], frames[0].K, cfg.verify_width)
        for k in [k for k in active if k != ref]:
            sc = verify.score(views, T, k, [j for j in active if j != k], cfg)
            checks[k] = sc
            if not sc.passed:
                failed[k] = f"the refined pose fails the final verification: {sc.reason}"
                guess[k] = T[k].copy()
        active = [k for k in active if k not in failed]
        wrong, contra = _contradicted(verify.contradictions(views, T, active, cfg), ref, ids, cfg)
        for k, why in wrong.items():
            failed[k] = why
            guess[k] = T[k].copy()
        active = [k for k in active if k not in failed]
    timing["verify_s"] = time.perf_counter() - t0
    # The depth-only people frames see the same static scene again: they sharpen the solver's sigma by sqrt(frames)
    # but not the error, which is systematic there (a slide the people pin to millimetres-to-centimetres): the flag
    # counts the colour frames' information only (4 dense frames unscaled flagged 5 cameras of the plain sweep, 2: 23).
    rep = np.sqrt(len(dense_frames) / n_colour)
    uncertain = {k: why for k in active if k != ref and k in stats and (why := uncertainty(stats[k], cfg, rep))} if variant != "prior" else {}
    for k, why in contra.items():
        if k in active:
            uncertain[k] = "; ".join(w for w in (uncertain.get(k, ""), why) if w)
    return Start(T, active, failed, guess, prior, prior_poses, stats, assoc, notes, timing, checks, uncertain)


def _contradicted(pairs: list, ref: int, ids: list[str], cfg: CalibConfig) -> tuple[dict[int, str], dict[int, str]]:
    """({camera: why} to fail, {camera: why} to flag) from verify.contradictions' pairs at the refined poses. A camera
    whose depth contradicts the reference camera's is wrong relative to it (the reference defines the world): failed.
    Every other camera is flagged uncertain: of two that contradict each other at least one is wrong, and cameras
    placed relative to a wrong one agree with it (a group turned as one is consistent within itself), so none of them
    can vouch."""
    wrong: dict[int, str] = {}
    out: dict[int, str] = {}
    if not pairs:
        return wrong, out
    limit = f"(allowed {100 * cfg.verify_max_front:g}%)"
    listed = ", ".join(f"{ids[k]}-{ids[j]} {100 * share:.0f}%" for k, j, share, _ in pairs)
    against: dict[int, list[str]] = {}
    for k, j, share, land in sorted(pairs, key=lambda p: (ref not in p[:2], -p[2])):  # the reference's first
        for a, b in ((k, j), (j, k)):
            if a == ref:
                continue
            what = f"{100 * share:.0f}% of the {land} points it and {ids[b]} have in common lie in space the other saw empty {limit}"
            if b == ref:
                wrong[a] = (f"its depth contradicts the reference camera {ids[ref]}'s at the refined poses: {what}; its pose relative to the "
                            "reference is wrong (cameras wrong together with it, e.g. a group turned as one, vouched for it in the pooled check)")
            against.setdefault(a, []).append(what)
    for a, whats in against.items():
        if a not in wrong:
            out[a] = f"its depth contradicts other cameras' at the refined poses ({'; '.join(whats)}): at least one of each pair is wrong"
    for k in range(len(ids)):
        if k != ref and k not in wrong and k not in out:
            out[k] = (f"the refined poses contradict each other ({listed} of the common points in space the other camera saw empty "
                      f"{limit}): some cameras are wrong, and a camera that agrees with a wrong one may be wrong with it")
    return wrong, out


def resolve_ties(frames, T: np.ndarray, active: list[int], ref: int, failed: dict, prior: P.Prior, cfg: CalibConfig, variant: str,
                 registered: bool = False, prepared: dict | None = None) -> dict:
    """Cameras the placement left "ambiguous" between passing candidates, settled where other evidence can:
    {camera: (pose, stats, note)}; the final verification still scores every pose placed here.

    close tie: the best two distinct candidates are < resolve_deg / resolve_t apart (e.g. two keypoint edges 3 deg /
      16 cm apart on plain walls: the verification's tolerance cannot tell them apart). The camera is refined from
      each against the refined cameras (held fixed, no prior pull); if both ends agree within resolve_agree_deg /
      resolve_agree_t the tie was the verification's blind spot, not an ambiguity of the depth. Different ends stay failed.
    turned tie (>= verify_distinct_deg apart) of a camera with keypoint edges, with registered color (a square bare room lines up under 90-deg turns; the texture does not): the
      distinct candidates' gray-value NCC with the refined cameras (photometric.camera_scores); one that reaches
      photo_min_ncc and beats every other by resolve_ncc_margin is refined (others fixed) and placed."""
    from spark_cli.calib.photometric import camera_scores, step_for

    out = {}
    if not active:
        return out
    n = len(T)

    def refine_from(k, Tk):
        W = T.copy()
        W[k] = Tk
        cv = [np.zeros((6, 6)) if j != k else 1e6 * np.eye(6) for j in range(n)]  # no pull towards the start
        Tr, stats, bad, _ = refine_static(frames, W, active + [k], ref, W.copy(), cv, prior.matches, cfg, variant, fixed=tuple(active),
                                          prepared=prepared)
        return (None, None) if k in bad else (Tr[k], stats[k])

    for k, why in list(failed.items()):
        d = prior.decisions.get(k)
        if d is None or not why.startswith("ambiguous: two registrations") or not d.candidates:
            continue
        groups = []  # the best passing candidate of each distinct pose
        for c in d.candidates:
            if c.score is not None and c.score.passed and all(verify.distinct(c.T, g.T, cfg) for g in groups):
                groups.append(c)
        if len(groups) < 2:
            continue
        best, rival = groups[0], groups[1]
        deg, dist = se3.pose_error(best.T, rival.T)
        if deg <= cfg.resolve_deg and dist <= cfg.resolve_t:
            (A, st), (B, _) = refine_from(k, best.T), refine_from(k, rival.T)
            if A is None or B is None:
                continue
            r, t = se3.pose_error(A, B)
            if r <= cfg.resolve_agree_deg and t <= cfg.resolve_agree_t:
                out[k] = (A, st, f"the placement's tie ({deg:.1f} deg / {100 * dist:.0f} cm between {best.source} and {rival.source}) "
                                 f"refines to one pose from both ({r:.3f} deg / {1000 * t:.1f} mm apart): placed")
            continue
        textured = any(k in (e.i, e.j) for e in prior.edges)  # keypoint edges: texture the colors can be compared on
        if not registered or cfg.photo_min_ncc <= 0 or deg < cfg.verify_distinct_deg or not textured:
            # Turns of a camera with keypoints only: a slide along a plain wall keeps its smooth colors correlated
            # (plain-people seed 5: a pose 1.2 m along the wall won at NCC 0.90 vs 0.48), and so do a plain room's turns
            # (seed 29: a 120-deg turn won at NCC 0.97 vs -0.98).
            continue
        fr = frames[0]
        ncc = []
        for g in groups:
            W = T.copy()
            W[k] = g.T
            vals = [s.ncc for s in camera_scores(fr, W, k, active, step=step_for(fr)).values() if np.isfinite(s.ncc)]
            ncc.append(max(vals) if vals else float("nan"))
        order = sorted(range(len(groups)), key=lambda i: -(ncc[i] if np.isfinite(ncc[i]) else -9))
        top = order[0]
        others = [ncc[i] for i in order[1:]]
        if not np.isfinite(ncc[top]) or ncc[top] < cfg.photo_min_ncc or any(np.isfinite(v) and v > ncc[top] - cfg.resolve_ncc_margin for v in others):
            continue
        A, st = refine_from(k, groups[top].T)
        if A is not None:
            rest = ", ".join(f"{v:.2f}" for v in others)
            out[k] = (A, st, f"the placement's tie between {len(groups)} poses up to {deg:.0f} deg apart is settled by the colors: "
                             f"{groups[top].source} NCC {ncc[top]:.2f} vs {rest} (need >= {cfg.photo_min_ncc:g} and a lead of "
                             f"{cfg.resolve_ncc_margin:g}): placed")
    return out


def uncertainty(s, cfg: CalibConfig, rep: float = 1.0) -> str:
    """Why a placed camera's refined pose is not supported to the claimed accuracy ('' when it is): the solver's
    1-sigma (largest axis, joint or geometric-only, whichever is larger) times accuracy_sigmas above
    accuracy_rot_deg / accuracy_t (degenerate geometry, little overlap: the verification still passes it), or its
    depth fitting the others worse than the noise model (median |residual| / sigma above max_norm_residual: a pose
    the solve did not settle, or a depth the model does not describe). Measured on right poses: 8 x VGA textured
    rooms 0.4-1.0 mm / 0.01-0.02 deg 1-sigma, 6 x 320x240 on one frame 1.3-1.6 mm / 0.02-0.04 deg; median 0.18-0.25
    sigma. The errors were 1-4 sigma, so sigma is a scale, not a bound: the flag is for geometry that leaves a camera
    several mm loose, not a guarantee for the others. rep: the sigmas' factor for dense frames that repeat the scene."""
    why = []
    sr, st = rep * max(s.sigma_rot_deg, s.geo_sigma_rot_deg), rep * max(s.sigma_t_mm, s.geo_sigma_t_mm) / 1000
    k = cfg.accuracy_sigmas
    if k * sr > cfg.accuracy_rot_deg or k * st > cfg.accuracy_t:
        ax = ", ".join(f"{a:+.2f}" for a in s.weak_axis)
        why.append(f"poorly constrained: 1-sigma {sr:.3f} deg / {1000 * st:.1f} mm (weakest along ({ax}) in the reference frame), "
                   f"{k:g} sigma exceed the {cfg.accuracy_rot_deg:g} deg / {1000 * cfg.accuracy_t:g} mm claimed: little or "
                   "one-sided overlap (e.g. one wall); add a camera or texture-rich geometry between it and its partners")
    if k * s.creep[0] > cfg.accuracy_rot_deg or k * s.creep[1] / 1000 > cfg.accuracy_t:
        # Re-association is ICP-like: a camera still creeping one way in the last rounds sits in a shallow valley
        # whose floor is elsewhere, and its covariance describes the last associations, not the valley (plain-people
        # seed 27: a facing group crept 0.5-0.8 mm a round and ended 18.5 mm off with a 1-mm sigma).
        why.append(f"the joint refinement was still creeping one way when it stopped (about {s.creep[1]:.1f} mm / {s.creep[0]:.3f} deg "
                   f"more by its last rounds' trend; {k:g} x that exceeds the {cfg.accuracy_rot_deg:g} deg / "
                   f"{1000 * cfg.accuracy_t:g} mm claimed): a shallow valley, so the pose may be off by more than the claimed accuracy")
    if np.isfinite(s.norm_residual) and s.norm_residual > cfg.max_norm_residual:
        why.append(f"its depth fits the other cameras' worse than the noise model (median residual {s.norm_residual:.2f} sigma > "
                   f"{cfg.max_norm_residual:g}): the pose may be off by more than the claimed accuracy")
    return "; ".join(why)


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
    t_start, c_start = time.perf_counter(), time.process_time()

    # Frames for the static prior and refinement: spread over the range offline; the first ones online.
    pos = list(range(min(cfg.frames, len(reader)))) if online else _spread(len(reader), cfg.frames)
    bar = tqdm(total=len(pos), desc="calibrate: read", unit="frame", disable=not progress, leave=False)
    frames = []
    for p in pos:
        frames.append(reader[p])
        bar.update(1)
    bar.close()
    # Depth of more frames for the people tracks (calib/people.py) and the dense term: depth only.
    depth_reader = copy.copy(reader)
    depth_reader.load_color = False
    motion = [] if online or not cfg.people_frames else [depth_reader[p] for p in _spread(len(reader), cfg.people_frames) if p not in pos]
    timing["read_s"] = time.perf_counter() - t_start
    st = initial(frames, ref, cfg, rig.color_registered, prior_file, variant, online, root=reader.root, motion=motion)
    T, active, failed, prior, prior_poses, assoc, notes = st.T, st.active, st.failed, st.prior, st.prior_poses, st.assoc, st.notes
    kind = cfg.prior
    timing.update(st.timing)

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
    # CPU seconds of this process (all its threads): on a shared machine the wall clock mostly measures the others.
    timing["cpu_s"] = time.process_time() - c_start

    # World: the reference camera's frame, or rig.yaml's world anchored at the reference camera's pose.
    anchor = rig.cameras[ref].T_world_cam
    A = np.eye(4) if anchor is None else anchor
    keep = [k for k in range(n) if k not in failed]
    poses = A[None] @ T[keep]
    ser = None if series is None else A[None, None] @ series[:, keep]
    for k, reason in sorted(failed.items()):
        events.append({"frame": None, "camera": ids[k], "event": "failed", "detail": f"camera {ids[k]} not calibrated: {reason}"})
    for k, reason in sorted(st.uncertain.items()):
        events.append({"frame": None, "camera": ids[k], "event": "uncertain", "detail": f"camera {ids[k]} placed but uncertain: {reason}"})
    cams_rep = {ids[k]: camera_row(st, k, ref) for k in keep}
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
        "uncertain": {ids[k]: r for k, r in st.uncertain.items()},
        "placement": placement_report(st, ids),
        "notes": notes,
        "timing": timing,
    }
    guesses = {ids[k]: (r, A @ st.guess[k] if k in st.guess else None) for k, r in failed.items()}
    return Extrinsics([ids[k] for k in keep], poses, frames_out, ser, report, failed=guesses)


def camera_row(st: Start, k: int, ref: int) -> dict:
    """One report row: the refinement's numbers, which candidate won and by how much, the final verification."""
    s = st.stats.get(k)
    d = st.prior.decisions.get(k)
    c = st.checks.get(k)
    row = {"prior": st.prior.source[k] or "", "residual_mm": None, "rms_mm": None, "inliers": 0, "matches": 0,
           "sigma_rot_deg": 0.0, "sigma_t_mm": 0.0, "candidate": "reference" if k == ref else (d.source if d else ""),
           "candidates": len(d.candidates) if d else 0, "margin": _finite(d.margin) if d else None, "verify": c.score if c else None,
           "free_space": c.front if c else None, "uncertain": st.uncertain.get(k), "norm_residual": None, "creep_mm": None}
    if s is not None:
        row.update(residual_mm=s.residual_mm, rms_mm=s.rms_mm, inliers=s.inliers, matches=s.matches,
                   sigma_rot_deg=0.0 if k == ref else s.sigma_rot_deg, sigma_t_mm=0.0 if k == ref else s.sigma_t_mm,
                   norm_residual=_finite(s.norm_residual), creep_mm=s.creep[1])
    return row


def _finite(x):
    return float(x) if x is not None and np.isfinite(x) else None


def placement_report(st: Start, ids: list[str]) -> dict:
    """Per non-reference camera: every candidate scored (source, score, agree, free-space share), the winner, the margin."""
    out = {}
    for k, d in st.prior.decisions.items():
        out[ids[k]] = {"winner": d.source, "accepted": d.accepted, "margin": _finite(d.margin), "reason": d.reason, "note": d.note,
                       "candidates": [{"source": c.source, "score": c.score.score, "agree": c.score.agree, "free_space": c.score.front,
                                       "normals": c.score.normals, "points": c.score.landed, "people_coincide": c.score.dyn_agree,
                                       "passed": c.score.passed}
                                      for c in d.candidates if c.score is not None]}
    return out


def format_report(ex: Extrinsics) -> str:
    """The report as a table (one row per camera), then events and failures."""
    rep = ex.report
    lines = [f"reference {rep['reference']}   world: {rep['world']}   prior: {rep['prior']}   variant: {rep['variant']}"
             + ("   online" if rep.get("online") else "")]
    lines += [f"  {n}" for n in rep.get("notes", [])]
    lines.append(f"{'camera':<10}{'prior':<12}{'residual mm':>12}{'rms mm':>9}{'inliers':>9}{'matches':>9}{'sigma deg':>11}{'sigma mm':>10}"
                 f"{'cands':>7}{'margin':>8}{'verify':>8}")
    fmt = lambda v, spec: ("-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)).rjust(int(spec.split(".")[0]))
    for cid, r in rep["cameras"].items():
        lines.append(f"{cid:<10}{r['prior']:<12}{fmt(r['residual_mm'], '12.2f')}{fmt(r['rms_mm'], '9.2f')}{r['inliers']:>9d}{r['matches']:>9d}"
                     f"{fmt(r['sigma_rot_deg'], '11.3f')}{fmt(r['sigma_t_mm'], '10.2f')}"
                     f"{r.get('candidates', 0):>7d}{fmt(r.get('margin'), '8.2f')}{fmt(r.get('verify'), '8.2f')}")
    for cid, p in rep.get("placement", {}).items():
        if p.get("note") and p.get("accepted"):
            lines.append(f"placement: {cid} {p['winner']}: {p['note']}")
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
