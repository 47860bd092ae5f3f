"""Benchmark: where FUSE-Flow's precision and recall go, against the raw merge, depth-cut raw merges and Open3D TSDF.

    PYTHONPATH=. .venv/bin/python bench/fusion_quality.py                              # 8 cams VGA, seeds 11,12 (reporting)
    PYTHONPATH=. .venv/bin/python bench/fusion_quality.py --size 320x240 --seeds 1     # tuning seed, small rigs

Rigs (`spark synth`, Kinect v1 noise, rendered once under --root) of every --scenes x --seeds, fused with the gt
poses. Metrics are Tanks-and-Temples precision / recall / F at 1 and 2 cm (spark_cli.metrics.surface, the same
code as `spark eval`): precision over output points, recall over gt surface samples that some camera sees.
Every number is pooled over the frames of a rig and split by range band (near < 2 m, mid 2-3.5 m, far > 3.5 m):
a gt sample's range is its depth in the nearest camera that sees it, an output point takes the band of its
nearest visible gt sample. The diagnostic table splits recall at 1 cm of the gt samples by how many cameras see
them, by the incidence angle in the nearest seeing camera and by closeness to a depth edge there (a valid
neighbour within 3 px differs by > 5 cm + 3 % z, or a hole). For SPARK it also prints the median error of its
points per number of agreeing views, and outlier rates (> 2 cm) next to the raw merge's.

Speed (--speed-base DIR): FUSE-Flow of this tree and of the tree DIR (e.g. a `git worktree` of the base commit)
timed in alternating child processes on the same frames (8 cams VGA dynamic, seed 0, 4 frames), compiled, one
thread, best of --rounds x --repeats passes each; prints wall-clock and the main thread's CPU time (which a shared
machine disturbs less: with one torch thread all of fusion runs on it) and the ratios. bench/fuse_vs_base.py
interleaves the two trees frame by frame (persistent workers) and is what docs/fusion.md quotes.

Methods: spark (the current config; --set fuse.KEY=VALUE ... overrides), raw (every valid pixel), raw<=Z (raw merge
of the pixels nearer than Z m: the depth cut a user of the raw merge would pick), tsdf (Open3D TSDF, 1 cm voxels,
weight threshold 1, as spark_cli.baselines.open3d_tsdf ships it). Tuning happens on seeds 1-2; reported numbers
come from other seeds (default 11,12).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, os.environ.get("SPARK_TREE", str(Path(__file__).resolve().parents[1])))

from spark_cli.baselines.open3d_tsdf import fuse_open3d_tsdf  # noqa: E402
from spark_cli.baselines.raw import fuse_raw  # noqa: E402
import yaml  # noqa: E402

from spark_cli.config import SynthConfig, load_config  # noqa: E402
from spark_cli.fusion.fuseflow import FuseFlow  # noqa: E402
from spark_cli.geometry import se3  # noqa: E402
from spark_cli.metrics.surface import SurfaceGT, precision_recall, visible  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402
from spark_cli.rig.reader import RigReader  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BANDS = (("near", 0.0, 2.0), ("mid", 2.0, 3.5), ("far", 3.5, np.inf))
TAUS = (0.01, 0.02)
ANGLES = ((0, 45), (45, 60), (60, 75), (75, 90))
VIEWS = ((1, 1), (2, 2), (3, 3), (4, 99))
EDGE_PX = 3


def ensure_rig(root: Path, scene: str, seed: int, w: int, h: int, cams: int, frames: int) -> Path:
    path = root / f"{scene}-s{seed}-{w}x{h}-c{cams}"
    if not (path / "rig.yaml").is_file():
        from spark_cli.synth import generate

        print(f"rendering {path} ...", flush=True)
        generate(path, SynthConfig(scene=scene, cams=cams, frames=frames, width=w, height=h, noise="kinect", seed=seed), progress=False, overwrite=True)
    return path


def edge_map(depth: np.ndarray) -> np.ndarray:
    """bool (H,W): within EDGE_PX pixels of a depth discontinuity or a hole of the measured depth."""
    d = torch.from_numpy(depth)[None, None]
    pad = torch.nn.functional.pad(d, (1, 1, 1, 1), mode="replicate")[0, 0]
    c = pad[1:-1, 1:-1]
    jump = torch.zeros_like(c, dtype=torch.bool)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        n = pad[1 + dy : 1 + dy + c.shape[0], 1 + dx : 1 + dx + c.shape[1]]
        jump |= (n == 0) | ((n - c).abs() > 0.05 + 0.03 * torch.minimum(n, c))
    jump &= c > 0
    k = 2 * EDGE_PX + 1
    return (torch.nn.functional.max_pool2d(jump[None, None].float(), k, 1, EDGE_PX)[0, 0] > 0).numpy()


def sample_attributes(fs, frame, poses, tol: float) -> dict:
    """Per visible gt sample: range (depth in the nearest seeing camera), cameras seeing it, incidence angle and
    edge proximity in the nearest seeing camera."""
    S = fs.visible_samples
    K = frame.K
    depth_in = np.full((len(poses), len(S)), np.inf)
    for i, T in enumerate(poses):
        seen = visible(S, fs.scene, K[i : i + 1], poses[i : i + 1], [frame.depth[i]], tol)
        depth_in[i, seen] = se3.apply(se3.inverse(T), S[seen])[:, 2]
    best = depth_in.argmin(0)
    rng = depth_in[best, np.arange(len(S))]
    ncam = np.isfinite(depth_in).sum(0)
    # Incidence angle and edge closeness in the nearest seeing camera.
    import open3d as o3d

    o = poses[best, :3, 3]
    rays = np.concatenate([o, S - o], 1).astype(np.float32)
    hit = fs.scene.cast_rays(o3d.core.Tensor(rays))
    n = hit["primitive_normals"].numpy()
    dirs = (S - o) / np.linalg.norm(S - o, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.abs((n * dirs).sum(1)), 0, 1)))
    edge = np.zeros(len(S), bool)
    for i, T in enumerate(poses):
        m = best == i
        if not m.any():
            continue
        pc = se3.apply(se3.inverse(T), S[m])
        u = np.floor(K[i, 0, 0] * pc[:, 0] / pc[:, 2] + K[i, 0, 2]).astype(int)
        v = np.floor(K[i, 1, 1] * pc[:, 1] / pc[:, 2] + K[i, 1, 2]).astype(int)
        H, W = frame.depth[i].shape
        edge[m] = edge_map(frame.depth[i])[v.clip(0, H - 1), u.clip(0, W - 1)]
    return {"range": rng, "ncam": ncam, "angle": angle, "edge": edge}


def band_of(r: np.ndarray) -> np.ndarray:
    out = np.zeros(len(r), np.int64)
    for b, (_, lo, hi) in enumerate(BANDS):
        out[(r >= lo) & (r < hi)] = b
    return out


class Pool:
    """Distances pooled over the frames of one rig and method: output points (with band) and gt samples."""

    def __init__(self):
        self.d_out, self.b_out, self.d_gt, self.attr, self.views = [], [], [], [], []

    def add(self, d_out, b_out, d_gt, attr, views):
        self.d_out.append(d_out), self.b_out.append(b_out), self.d_gt.append(d_gt), self.attr.append(attr), self.views.append(views)

    def cat(self):
        a = {k: np.concatenate([x[k] for x in self.attr]) for k in self.attr[0]}
        v = None if self.views[0] is None else np.concatenate(self.views)
        return np.concatenate(self.d_out), np.concatenate(self.b_out), np.concatenate(self.d_gt), a, v


def prf(d_out, d_gt) -> dict:
    res = {}
    for tau in TAUS:
        p, r, f = precision_recall(d_out, d_gt, tau)
        k = f"{tau * 100:g}cm"
        res.update({f"p_{k}": p, f"r_{k}": r, f"f_{k}": f})
    res["outlier_rate"] = float((d_out > 0.02).mean()) if len(d_out) else float("nan")
    res["points"] = int(len(d_out))
    return res


def summarize(pool: Pool, sub: float) -> dict:
    d_out, b_out, d_gt, attr, views = pool.cat()
    gb = band_of(attr["range"])
    res = {"all": prf(d_out, d_gt)}
    res["all"]["points"] = int(len(d_out) / sub / len(pool.d_out))  # per frame
    for b, (name, _, _) in enumerate(BANDS):
        res[name] = prf(d_out[b_out == b], d_gt[gb == b])
        res[name]["gt_share"] = float((gb == b).mean())
        res[name]["out_share"] = float((b_out == b).mean())
    diag = {}
    for lo, hi in VIEWS:
        m = (attr["ncam"] >= lo) & (attr["ncam"] <= hi)
        diag[f"cams {lo}" + ("+" if hi > 9 else "")] = (float((d_gt[m] <= 0.01).mean()) if m.any() else float("nan"), float(m.mean()))
    for lo, hi in ANGLES:
        m = (attr["angle"] >= lo) & (attr["angle"] < hi)
        diag[f"angle {lo}-{hi}"] = (float((d_gt[m] <= 0.01).mean()) if m.any() else float("nan"), float(m.mean()))
    for name, m in (("edge", attr["edge"]), ("not edge", ~attr["edge"])):
        diag[name] = (float((d_gt[m] <= 0.01).mean()) if m.any() else float("nan"), float(m.mean()))
    res["recall_1cm_by"] = diag
    if views is not None:
        res["median_err_mm_by_views"] = {int(k): (float(np.median(d_out[views == k]) * 1e3), int((views == k).sum())) for k in range(1, 6) if (views == k).sum() > 50}
        res["outliers_by_views"] = {int(k): float((d_out[views == k] > 0.02).mean()) for k in range(1, 6) if (views == k).sum() > 50}
        res["median_err_mm_by_band_views"] = {
            name: {int(k): float(np.median(d_out[(b_out == b) & (views == k)]) * 1e3) for k in range(1, 5) if ((b_out == b) & (views == k)).sum() > 50}
            for b, (name, _, _) in enumerate(BANDS)
        }
    return res


def run_rig(root: Path, methods: dict, frames: int, samples: int, max_points: int, tol: float, seed: int = 0) -> dict:
    reader = RigReader(root)
    gt = GroundTruth(root)
    poses_all = gt.poses(reader.rig.ids)
    surf = SurfaceGT(gt.scene_mesh_path, samples, seed)
    pools = {m: Pool() for m in methods}
    subs = {}
    secs = {m: [] for m in methods}
    for i in range(min(frames, len(reader))):
        frame = reader[i]
        t = frame.index
        poses = poses_all[t]
        fs = surf.frame(gt.dynamic_mesh_path(t), frame.K, poses, frame.depth, tol, t)
        attr = sample_attributes(fs, frame, poses, tol)
        tree = cKDTree(fs.visible_samples)
        gband = band_of(attr["range"])
        for name, fn in methods.items():
            t0 = time.perf_counter()
            cloud = fn(frame, poses)
            secs[name].append(time.perf_counter() - t0)
            pts = np.asarray(cloud.points, np.float64)
            rs = np.random.default_rng(seed + t)
            sel = rs.choice(len(pts), max_points, replace=False) if len(pts) > max_points else np.arange(len(pts))
            subs[name] = len(sel) / max(len(pts), 1)
            d_out = fs.distance(pts[sel])
            _, nn = tree.query(pts[sel], k=1)
            d_gt, _ = cKDTree(pts).query(fs.visible_samples, k=1, distance_upper_bound=0.05) if len(pts) else (np.full(len(fs.visible_samples), np.inf), None)
            views = None if cloud.views is None or name != "spark" and not name.startswith("spark") else np.asarray(cloud.views)[sel]
            pools[name].add(d_out, gband[nn], d_gt, attr, views)
    return {m: {**summarize(pools[m], subs[m]), "seconds_per_frame": float(np.mean(secs[m]))} for m in methods}


def depth_cut(z: float):
    def fn(frame, poses):
        return fuse_raw(replace(frame, depth=[np.where(d <= z, d, 0).astype(np.float32) for d in frame.depth]), poses)

    return fn


def print_rig(name: str, res: dict) -> None:
    print(f"\n## {name}")
    print("| method | P@1 | R@1 | F@1 | P@2 | R@2 | F@2 | out>2cm | points/frame | " + " | ".join(f"{b} P@1/R@1/F@1" for b, _, _ in BANDS) + " |")
    print("|---" * (9 + len(BANDS)) + "|")
    for m, r in res.items():
        a = r["all"]
        bands = " | ".join(f"{r[b]['p_1cm']:.3f}/{r[b]['r_1cm']:.3f}/{r[b]['f_1cm']:.3f}" for b, _, _ in BANDS)
        print(f"| {m} | {a['p_1cm']:.3f} | {a['r_1cm']:.3f} | {a['f_1cm']:.3f} | {a['p_2cm']:.3f} | {a['r_2cm']:.3f} | {a['f_2cm']:.3f} | {a['outlier_rate'] * 100:.2f} % | {a['points']} | {bands} |")
    first = next(iter(res.values()))
    print("gt share per band: " + ", ".join(f"{b} {first[b]['gt_share'] * 100:.1f} %" for b, _, _ in BANDS))
    keys = list(first["recall_1cm_by"])
    print("\nrecall at 1 cm by | " + " | ".join(f"{k} ({first['recall_1cm_by'][k][1] * 100:.0f} %)" for k in keys))
    for m, r in res.items():
        print(f"{m} | " + " | ".join(f"{r['recall_1cm_by'][k][0]:.3f}" for k in keys))
    for m, r in res.items():
        if "median_err_mm_by_views" in r:
            print(f"{m}: median error (mm, points) by views: " + ", ".join(f"{k}: {e:.2f} ({n})" for k, (e, n) in r["median_err_mm_by_views"].items())
                  + "; outliers by views: " + ", ".join(f"{k}: {o * 100:.2f} %" for k, o in r["outliers_by_views"].items()))
            print(f"{m}: median error (mm) by band and views: " + "; ".join(f"{b} " + ", ".join(f"{k}: {e:.2f}" for k, e in v.items()) for b, v in r["median_err_mm_by_band_views"].items()))


def edge_stats(root: Path, cfg) -> None:
    """Readings beside a depth edge (no centred window explained, a 3x3 window beside them is): distance to the gt
    surface of the raw reading and of the mean over those windows, per range bin (the choice between them)."""
    import open3d as o3d

    from spark_cli.fusion import confidence as cf

    reader, gt = RigReader(root), GroundTruth(root)
    frame = reader[0]
    poses = gt.poses(reader.rig.ids)[frame.index]
    scene = o3d.t.geometry.RaycastingScene()
    for p in (gt.scene_mesh_path, gt.dynamic_mesh_path(frame.index)):
        if p is not None:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(p))))
    D = torch.from_numpy(np.stack(frame.depth))
    N, H, W = D.shape
    B = cf.margin(cfg.fuse)
    Dp = cf.pad_depth(D, border=B)
    bd = cf.border_distance(torch.tensor([[W, H]] * N, dtype=torch.float32), H, W)
    n3, S3, E3, ok1 = cf.window_sums(Dp, *cf.box_sums(Dp), bd, cfg.fuse)
    nb = cf.box(ok1 * cf.crop(n3, B - 3), 1)
    mean = (cf.box(ok1 * cf.crop(S3, B - 3), 1) / nb.clamp(min=1.0)).numpy()
    rad = cf.estimate(D, torch.from_numpy(frame.K).float(), cfg.fuse)[4].numpy()
    side = (rad == 0) & (nb.numpy() > 0.5) & (D.numpy() > 0)
    rows = []
    for i in range(N):
        v, u = np.nonzero(side[i])
        K = frame.K[i]
        for z in (D[i].numpy()[v, u], mean[i][v, u]):
            pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
            rows.append(scene.compute_distance(o3d.core.Tensor(se3.apply(poses[i], pc).astype(np.float32))).numpy())
    z = np.concatenate([D[i].numpy()[side[i]] for i in range(N)])
    d_raw, d_mean = np.concatenate(rows[0::2]), np.concatenate(rows[1::2])
    print(f"\n## {root.name}: readings beside an edge ({len(z)}), distance to the gt surface")
    print("| range (m) | readings | raw: median mm / within 1 cm | window mean: median mm / within 1 cm |\n|---|---|---|---|")
    for lo in np.arange(1.0, 5.0, 0.5):
        m = (z >= lo) & (z < lo + 0.5)
        if m.sum() >= 30:
            print(f"| {lo:.1f}-{lo + 0.5:.1f} | {m.sum()} | {np.median(d_raw[m]) * 1e3:.1f} / {(d_raw[m] < 0.01).mean():.2f} | {np.median(d_mean[m]) * 1e3:.1f} / {(d_mean[m] < 0.01).mean():.2f} |")


def speed_child(rig: Path, frames: int, repeats: int) -> None:
    """Time FuseFlow (compiled, 1 thread) of the spark_cli on sys.path: prints ms per frame (best of repeats)."""
    from spark_cli.config import FuseConfig

    reader = RigReader(rig)
    fr = [reader[i] for i in range(min(frames, len(reader)))]
    poses = GroundTruth(rig).poses(reader.rig.ids)
    fuser = FuseFlow(FuseConfig(compile="on", threads=1, device="cpu"), reader.cameras, "cpu")
    fuser.fuse_frame(fr[0], poses[fr[0].index])  # compile
    best, cpu = np.inf, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        for f in fr:
            n = len(fuser.fuse_frame(f, poses[f.index]))
        best = min(best, (time.perf_counter() - t0) / len(fr))
        cpu = min(cpu, (time.thread_time() - c0) / len(fr))
    print(json.dumps({"ms": best * 1e3, "cpu_ms": cpu * 1e3, "points": n}))


def speed(base: Path, root: Path, rounds: int, repeats: int) -> dict:
    """Alternate child processes of this tree and `base` on the same rig; best ms per frame of each."""
    import subprocess

    rig = ensure_rig(root, "dynamic", 0, 640, 480, 8, 4)
    trees = {"base": Path(base).resolve(), "this": Path(__file__).resolve().parents[1]}
    ms = {k: [] for k in trees}
    cpu = {k: [] for k in trees}
    for _ in range(rounds):
        for name, tree in trees.items():
            env = {**os.environ, "SPARK_TREE": str(tree), "PYTHONPATH": str(tree)}
            cmd = [sys.executable, __file__, "--speed-child", str(rig), "--repeats", str(repeats)]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
            r = json.loads(out)
            ms[name].append(r["ms"])
            cpu[name].append(r["cpu_ms"])
            load = os.getloadavg()[0]
            print(f"  {name}: {r['ms']:.1f} ms/frame wall, {r['cpu_ms']:.1f} ms/frame thread CPU ({r['points']} points), load {load:.2f}", flush=True)
    res = {"wall": {k: min(v) for k, v in ms.items()}, "cpu": {k: min(v) for k, v in cpu.items()}}
    for kind, r in res.items():
        print(f"speed (compiled, 1 thread, best of {rounds} x {repeats}, {kind}): base {r['base']:.1f} ms/frame, this {r['this']:.1f} ms/frame, "
              f"this / base = {r['this'] / r['base']:.3f}")
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="structured,complex,dynamic")
    ap.add_argument("--seeds", default="11,12", help="scene/noise seeds (tuning used 1,2: report on others)")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--cams", type=int, default=8)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--methods", default="spark,raw,raw<=2.5,raw<=3,raw<=3.5,raw<=4,raw<=5,tsdf")
    ap.add_argument("--set", action="append", default=[], help="config override for spark, e.g. fuse.sigma_allow=0.01")
    ap.add_argument("--samples", type=int, default=50000, help="gt surface samples per frame")
    ap.add_argument("--max-points", type=int, default=200000, help="output points per frame scored for precision")
    ap.add_argument("--root", type=Path, default=REPO / "out/bench/quality")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--speed-base", type=Path, default=None, help="time this tree's FUSE-Flow against the tree DIR instead")
    ap.add_argument("--edge-stats", action="store_true", help="print raw vs window-mean error of the readings beside edges instead")
    ap.add_argument("--speed-child", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--rounds", type=int, default=3, help="--speed-base: alternating rounds")
    ap.add_argument("--repeats", type=int, default=3, help="--speed-base: timed passes over the frames per round")
    args = ap.parse_args(argv)
    if args.speed_child:
        return speed_child(args.speed_child, 4, args.repeats)
    if args.speed_base:
        load = os.getloadavg()
        print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
        return speed(args.speed_base, args.root, args.rounds, args.repeats)
    w, h = (int(x) for x in args.size.split("x"))
    cfg = load_config(None, {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)})
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; overrides: {args.set or 'none'}")
    out = {"load": load, "overrides": args.set, "rigs": {}}
    if args.edge_stats:
        for scene in args.scenes.split(","):
            for seed in (int(x) for x in args.seeds.split(",")):
                edge_stats(ensure_rig(args.root, scene, seed, w, h, args.cams, args.frames), cfg)
        return out
    for scene in args.scenes.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            root = ensure_rig(args.root, scene, seed, w, h, args.cams, args.frames)
            cams = RigReader(root).cameras
            methods = {}
            for m in args.methods.split(","):
                if m == "spark":
                    methods[m] = FuseFlow(cfg.fuse, cams, "cpu").fuse_frame
                elif m == "raw":
                    methods[m] = fuse_raw
                elif m.startswith("raw<="):
                    methods[m] = depth_cut(float(m[5:]))
                elif m == "tsdf":
                    methods[m] = fuse_open3d_tsdf
                else:
                    raise SystemExit(f"unknown method {m}")
            res = run_rig(root, methods, args.frames, args.samples, args.max_points, 0.02)
            out["rigs"][root.name] = res
            print_rig(root.name, res)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
