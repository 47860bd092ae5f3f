"""Benchmark of `spark calibrate` (GMAC): accuracy, ablation, online jitter, bump recovery, real virtual rigs, speed.

    .venv/bin/python bench/calibrate.py --work /tmp/gmac-bench [--quick] [--skip-real] [--json out.json]

Synthetic rigs (8 cameras, 640x480, Kinect noise; structured / complex / dynamic) are rendered into --work once
and reused. Errors are relative to the reference camera (cam00), against exact gt/poses.npz:
  from nothing      --prior features, no initial extrinsics
  rig 10deg/20cm    --prior rig with every rig.yaml pose disturbed by exactly 10 deg / 20 cm
  prior / no_geo    ablation (paper Table II): the prior alone, Eq. 8 without L_geo
  online            per-frame series; jitter = mean frame-to-frame change of each camera (static rig); no_temp = without L_temp
  bump              camera 3 bumped by 3 deg / 8 cm at frame 5: detection frame and frames until it is under the target
Real virtual rigs (6 frames chosen by `spark import --cams 6`) are compared with their reference poses and by the
median cross-view surface gap (1 cm voxels, overlapping points only), ours vs reference.
Timings are wall-clock on this machine (shared with other jobs while measured: noisy).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spark_cli.calib.agreement import pair_icp, surface_gap  # noqa: E402
from spark_cli.calib.runner import calibrate  # noqa: E402
from spark_cli.config import CalibConfig, SynthConfig  # noqa: E402
from spark_cli.geometry import se3  # noqa: E402
from spark_cli.rig.format import load_rig, save_rig  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402
from spark_cli.rig.reader import RigReader  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def synth(work: Path, name: str, **kw) -> Path:
    from spark_cli.synth import generate

    out = work / name
    if not (out / "rig.yaml").is_file():
        generate(out, SynthConfig(**kw), progress=False, overwrite=True)
    return out


def perturbed_copy(root: Path, rot_deg: float, trans_m: float) -> Path:
    """The same rig with every rig.yaml pose disturbed by exactly rot_deg / trans_m (images linked, not copied)."""
    out = root.parent / f"{root.name}-perturbed"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir()
    for p in root.iterdir():
        if p.name != "rig.yaml":
            (out / p.name).symlink_to(p.resolve())
    rig = load_rig(root)
    rng = np.random.default_rng(7)
    gt = GroundTruth(root).poses(rig.ids)[0]
    for c, T in zip(rig.cameras, gt):
        c.T_world_cam = se3.perturb(T, rot_deg, trans_m, rng)
    save_rig(rig, out)
    return out


def errors(ex, root: Path, frame_pos: int | None = None) -> tuple[float, float]:
    gt = GroundTruth(root).poses(ex.cam_ids)
    if ex.series is None:
        t = 0
        P = ex.poses
    else:
        k = len(ex.frames) - 1 if frame_pos is None else frame_pos
        t, P = ex.frames[k], ex.series[k]
    r, d = se3.pose_error(se3.relative_to(P, 0), se3.relative_to(gt[t], 0))
    return float(r[1:].mean()), float(1000 * d[1:].mean())


def run(root: Path, cfg: CalibConfig, **kw):
    t0 = time.perf_counter()
    ex = calibrate(RigReader(root, frames=kw.pop("frames", None)), cfg, progress=False, **kw)
    return ex, time.perf_counter() - t0


def jitter(ex, cams=None) -> tuple[float, float]:
    S = ex.series if cams is None else ex.series[:, cams]
    r, d = se3.pose_error(S[1:], S[:-1])
    return float(r.mean()), float(1000 * d.mean())


def real_rig(work: Path, fmt: str, src: Path, name: str) -> Path | None:
    from spark_cli.rig.importers import import_recording

    if not src.is_dir():
        return None
    out = work / name
    if not (out / "rig.yaml").is_file():
        import_recording(fmt, src, out, cams=6, extrinsics=False)
    return out


def per_camera(ex, root: Path, t: int) -> str:
    gt = GroundTruth(root).poses(ex.cam_ids)[t]
    P = ex.poses if ex.series is None else ex.series[ex.frames.index(t)]
    rr, dd = se3.pose_error(se3.relative_to(P, 0), se3.relative_to(gt, 0))
    return ", ".join(f"{c} {r:.3f}/{1000 * d:.1f}" for c, r, d in zip(ex.cam_ids[1:], rr[1:], dd[1:]))


def sparse_rows(work: Path, rows: list, res: dict) -> None:
    """4 cameras 90 deg apart in a rectangular room (depth also matches under 90/180-degree turns) and the
    8-camera ring, both 320x240, rig.yaml 5 deg / 10 cm off, one camera bumped: per-camera errors (deg / mm),
    failures, moved events, typical online ms per frame."""
    for cams, frames, bump in ((4, 20, "2@12:3deg,5cm"), (8, 12, "2@5:3deg,5cm")):
        root = synth(work, f"sparse{cams}", scene="dynamic", cams=cams, frames=frames, width=320, height=240, fps=30, noise="kinect", seed=0,
                     perturb="5deg,10cm", bump=bump, color_format="jpg")
        for prior in ("auto", "rig"):
            ex, s = run(root, CalibConfig(prior=prior), online=True)
            moved = [(e["camera"], e["frame"]) for e in ex.report["events"] if e["event"] == "moved"]
            t = ex.report["timing"]
            res.setdefault("sparse", {})[f"{cams}cams {prior}"] = {"failed": ex.report["failed"], "moved": moved, "seconds": s, "timing": t}
            rows.append(f"| {cams} cams 320x240 | {prior}, online | calibrated: {per_camera(ex, root, frames - 1) or '-'}; failed: "
                        f"{', '.join(ex.report['failed']) or '-'} | moved {moved} | {s:.1f} | {t.get('online_median_ms', 0):.0f} ms/frame median |")
            print(rows[-1], flush=True)
        if cams == 8:
            # Per-frame cost side by side in this run: the previous per-frame settings (full 320 px maps, 20 solver
            # iterations) against the defaults (160 px maps, 3 iterations).
            ms = {}
            for name, kw in (("previous", dict(online_downsample=1, online_max_nfev=0)), ("now", {})):
                ex, s = run(root, CalibConfig(**kw), online=True)
                ms[name] = ex.report["timing"]["online_median_ms"]
            res["sparse"]["8cams per-frame ms"] = ms
            rows.append(f"| 8 cams 320x240 | online per frame | previous settings {ms['previous']:.0f} ms, now {ms['now']:.0f} ms "
                        f"({ms['previous'] / ms['now']:.1f}x) | | | median |")
            print(rows[-1], flush=True)


def load() -> str:
    """1-minute load average (the machine is shared: timings are only comparable at similar load)."""
    return f"{os.getloadavg()[0]:.2f}"


def online_rows(work: Path, rows: list, res: dict) -> None:
    """Online refinement at 8 x VGA: the steady-state per-frame cost (median), accuracy at the last frame, jitter,
    and a bump (cam03 3 deg / 8 cm at frame 5): detection, frames until back under the target, re-init cost."""
    for scene in ("structured", "complex", "dynamic"):
        root = synth(work, f"{scene}8", scene=scene, cams=8, frames=8, width=640, height=480, noise="kinect", seed=1)
        l0 = load()
        ex, s = run(root, CalibConfig(prior="features"), online=True)
        t = ex.report["timing"]
        r, d = errors(ex, root)
        jr, jt = jitter(ex)
        res.setdefault("online", {})[scene] = {"rot_deg": r, "trans_mm": d, "jitter_deg": jr, "jitter_mm": jt, "timing": t, "load": [l0, load()]}
        rows.append(f"| {scene} 8 x VGA | online, last frame | {r:.3f} | {d:.2f} | jitter {jr:.4f} deg / {jt:.3f} mm | "
                    f"{t['online_median_ms']:.0f} ms median ({t['online_ms_per_frame']:.0f} mean) | load {l0}-{load()} |")
        print(rows[-1], flush=True)
        if scene == "structured":
            # The same with depth decoded between the steps instead of by background threads: the step's own cost
            # (on 2 shared cores the decoding threads otherwise compete with the step for the same CPU).
            l0 = load()
            ex, s = run(root, CalibConfig(prior="features", online_prefetch=0), online=True)
            t = ex.report["timing"]
            res["online"]["structured, decode between steps"] = {"timing": t, "load": [l0, load()]}
            rows.append(f"| {scene} 8 x VGA | online, depth decoded between steps | | | | {t['online_median_ms']:.0f} ms median "
                        f"({t['online_ms_per_frame']:.0f} mean) | load {l0}-{load()} |")
            print(rows[-1], flush=True)
    root = synth(work, "bump8", scene="structured", cams=8, frames=14, width=640, height=480, noise="kinect", seed=2, bump="3@5:3deg,8cm")
    l0 = load()
    ex, s = run(root, CalibConfig(prior="features"), online=True)
    moved = [(e["camera"], e["frame"]) for e in ex.report["events"] if e["event"] == "moved"]
    gt = GroundTruth(root).poses(ex.cam_ids)
    under = []
    for k, t in enumerate(ex.frames):
        rr, dd = se3.pose_error(se3.relative_to(ex.series[k], 0)[3], se3.relative_to(gt[t], 0)[3])
        under.append(bool(rr <= 0.1 and dd <= 0.005))
    back = next((t - 5 for k, t in enumerate(ex.frames) if t >= 5 and all(under[k:])), None)
    others = [k for k in range(1, 8) if k != 3]
    jr, jt = jitter(ex, others)
    tm = ex.report["timing"]
    res.setdefault("online", {})["bump"] = {"moved": moved, "frames_to_target": back, "timing": tm, "jitter_others": [jr, jt]}
    rows.append(f"| bump cam03 3deg/8cm @5, 8 x VGA | detected {moved} | under 0.1 deg / 5 mm from {back} frames after on | "
                f"jitter of the others {jr:.4f} deg / {jt:.3f} mm | {tm['online_median_ms']:.0f} ms median, re-init frame "
                f"{tm.get('online_reinit_ms', float('nan')):.0f} ms | load {l0}-{load()} |")
    print(rows[-1], flush=True)


def real_rows(work: Path, rows: list, res: dict) -> None:
    """Virtual rigs from the shared recordings: our poses against the data set's reference poses (not truth).

    Per camera: the difference to the reference (relative to cam00), the same after refining from the reference
    poses instead of from nothing (start-independence), and for every overlapping pair with it an independent
    point-to-plane ICP (Open3D, 1 cm voxels) started from the *reference* relative pose: how far it moves and
    how far from our relative pose it ends. Plus the median cross-view surface gap with either pose set."""
    for fmt, src, name, prior in (("redwood", SHARED / "livingroom1-part", "livingroom6", "features"),
                                  ("7scenes", SHARED / "7scenes-part", "7scenes6", "geometric")):
        root = real_rig(work, fmt, src, name)
        if root is None:
            continue
        l0 = load()
        ex, s = run(root, CalibConfig(prior=prior))
        fr = RigReader(root, color=False)[0]
        ids = [c.id for c in fr.cameras]
        cams = [ids.index(c) for c in ex.cam_ids]
        P = se3.relative_to(ex.poses, 0)
        G = se3.relative_to(GroundTruth(root).poses(ex.cam_ids)[0], 0)
        # Refinement started from the reference poses (rig.yaml = reference), with the same method.
        exr, _ = run(perturbed_copy(root, 0.0, 0.0), CalibConfig(prior="rig"))
        R = se3.relative_to(exr.poses, 0)
        rr, dd = se3.pose_error(P, G)
        sr, sd = se3.pose_error(P, R)
        ours, ref = surface_gap(fr, P, cams), surface_gap(fr, G, cams)
        pair_T = {}
        icp = {}  # camera -> list of (partner, ICP move from reference (deg, mm), ICP end vs ours (deg, mm))
        for a_ in range(len(cams)):
            for b_ in range(a_ + 1, len(cams)):
                Tref = np.linalg.inv(G[a_]) @ G[b_]
                T, fit = pair_icp(fr, cams[a_], cams[b_], Tref)
                if fit < 0.15:  # too little overlap for a pairwise ICP to mean anything
                    continue
                pair_T[(a_, b_)] = T
                mv, eo = se3.pose_error(T, Tref), se3.pose_error(T, np.linalg.inv(P[a_]) @ P[b_])
                for k, other in ((a_, b_), (b_, a_)):
                    icp.setdefault(k, []).append((other, mv[0], 1000 * mv[1], eo[0], 1000 * eo[1]))
        # Do the pairwise ICP results fit together? Loop error of every triangle of overlapping pairs: rigid poses
        # can only be as consistent as the depth itself is.
        loops = []
        for a_, b_, c_ in itertools.combinations(range(len(cams)), 3):
            if (a_, b_) in pair_T and (b_, c_) in pair_T and (a_, c_) in pair_T:
                e = se3.pose_error(pair_T[(a_, b_)] @ pair_T[(b_, c_)] @ np.linalg.inv(pair_T[(a_, c_)]), np.eye(4))
                loops.append((e[0], 1000 * e[1]))
        loops = np.array(loops).reshape(-1, 2)
        per = []
        for k in range(1, len(cams)):
            v = icp.get(k, [])
            per.append({"camera": ex.cam_ids[k], "vs_ref": [float(rr[k]), float(1000 * dd[k])], "from_ref_start": [float(sr[k]), float(1000 * sd[k])],
                        "icp_from_ref_moves_max": [max((x[1] for x in v), default=0.0), max((x[2] for x in v), default=0.0)],
                        "icp_from_ref_end_vs_ours_max": [max((x[3] for x in v), default=0.0), max((x[4] for x in v), default=0.0)],
                        "pairs": len(v)})
        res["real"][name] = {"prior": prior, "seconds": s, "failed": ex.report["failed"], "gap_ours_mm": ours, "gap_ref_mm": ref,
                             "gap_from_ref_start_mm": surface_gap(fr, R, cams), "cameras": per, "load": [l0, load()],
                             "icp_loop_error": {"triangles": len(loops), "median": np.median(loops, 0).tolist() if len(loops) else None,
                                                "max": loops.max(0).tolist() if len(loops) else None}}
        rows.append(f"| {name} ({prior}) | vs reference poses: max {rr.max():.2f} deg / {1000 * dd.max():.1f} mm, mean {rr[1:].mean():.2f} / "
                    f"{1000 * dd[1:].mean():.1f} | surface gap ours {ours:.2f} mm, reference {ref:.2f} mm | | {s:.1f} |")
        print(rows[-1], flush=True)
        if len(loops):
            print(f"|   pairwise ICP loop error over {len(loops)} triangles: median {np.median(loops[:, 0]):.2f} deg / {np.median(loops[:, 1]):.1f} mm, "
                  f"max {loops[:, 0].max():.2f} / {loops[:, 1].max():.1f} |", flush=True)
        for c in per:
            print(f"|   {c['camera']} | vs reference {c['vs_ref'][0]:.2f} deg / {c['vs_ref'][1]:.1f} mm | refined from the reference: "
                  f"{c['from_ref_start'][0]:.2f} / {c['from_ref_start'][1]:.1f} from ours | ICP from the reference ({c['pairs']} pairs) moves up to "
                  f"{c['icp_from_ref_moves_max'][0]:.2f} / {c['icp_from_ref_moves_max'][1]:.1f}, ends within {c['icp_from_ref_end_vs_ours_max'][0]:.2f} / "
                  f"{c['icp_from_ref_end_vs_ours_max'][1]:.1f} of ours |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="structured scene only")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sparse-only", action="store_true", help="only the 4-camera (symmetric room) and 8-camera 320x240 rows")
    ap.add_argument("--online-only", action="store_true", help="only the 8 x VGA online rows (per-frame cost, jitter, bump)")
    ap.add_argument("--real-only", action="store_true", help="only the virtual rigs from ../shared/data, with per-camera evidence")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    res: dict = {"synthetic": {}, "real": {}}
    rows = []
    if a.real_only:
        real_rows(a.work, rows, res)
        if a.json:
            a.json.write_text(json.dumps(res, indent=1, default=float))
        return
    if a.online_only:
        online_rows(a.work, rows, res)
        print("\n| rig | run | rot err deg | trans err mm | jitter | online per frame | load |\n|---|---|---|---|---|---|---|")
        print("\n".join(rows))
        if a.json:
            a.json.write_text(json.dumps(res, indent=1, default=float))
        return
    sparse_rows(a.work, rows, res)
    if a.sparse_only:
        print("\n| rig | run | per camera at the last frame (deg/mm), failed | moved | seconds | online |\n|---|---|---|---|---|---|")
        print("\n".join(rows))
        if a.json:
            a.json.write_text(json.dumps(res, indent=1, default=float))
        return
    scenes = ["structured"] if a.quick else ["structured", "complex", "dynamic"]
    for scene in scenes:
        root = synth(a.work, f"{scene}8", scene=scene, cams=8, frames=8, width=640, height=480, noise="kinect", seed=1)
        cfg = CalibConfig(prior="features")
        r = {}
        ex, s = run(root, cfg)
        r["from nothing"] = (*errors(ex, root), s, ex.report["timing"])
        for variant in ("prior", "no_geo"):
            ex, s = run(root, cfg, variant=variant)
            r[variant] = (*errors(ex, root), s)
        pr = perturbed_copy(root, 10.0, 0.20)
        ex, s = run(pr, CalibConfig(prior="rig"))
        r["rig 10deg/20cm"] = (*errors(ex, pr), s)
        ex, s = run(root, cfg, online=True)
        r["online"] = (*errors(ex, root), s, *jitter(ex), ex.report["timing"]["online_ms_per_frame"])
        ex, s = run(root, cfg, online=True, variant="no_temp")
        r["online no_temp"] = (*errors(ex, root), s, *jitter(ex), ex.report["timing"]["online_ms_per_frame"])
        res["synthetic"][scene] = r
        for k, v in r.items():
            rows.append(f"| {scene} | {k} | {v[0]:.3f} | {v[1]:.2f} | {v[2]:.1f} |" + (f" jitter {v[3]:.4f} deg / {v[4]:.3f} mm, {v[5]:.0f} ms/frame |" if k.startswith("online") else " |"))
        print("\n".join(rows[-len(r):]), flush=True)
    # Bump: detection and recovery.
    root = synth(a.work, "bump8", scene="structured", cams=8, frames=14, width=640, height=480, noise="kinect", seed=2, bump="3@5:3deg,8cm")
    ex, s = run(root, CalibConfig(prior="features"), online=True)
    moved = [e for e in ex.report["events"] if e["event"] == "moved"]
    gt = GroundTruth(root).poses(ex.cam_ids)
    back = None
    for k, t in enumerate(ex.frames):
        if t >= 5:
            rr, dd = se3.pose_error(se3.relative_to(ex.series[k], 0)[3], se3.relative_to(gt[t], 0)[3])
            if rr <= 0.1 and dd <= 0.005 and back is None:
                back = t - 5
    res["bump"] = {"events": moved, "frames_to_target": back, "seconds": s}
    rows.append(f"| bump cam03 3deg/8cm @5 | detected {[(e['camera'], e['frame']) for e in moved]} | under 0.1 deg / 5 mm after {back} frames | | {s:.1f} |")
    print(rows[-1], flush=True)
    if not a.skip_real:
        real_rows(a.work, rows, res)
    print("\n| rig | run | rot err deg | trans err mm | seconds | online |\n|---|---|---|---|---|---|")
    print("\n".join(rows))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
