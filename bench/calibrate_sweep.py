"""`spark calibrate` from nothing over a family of random scenes: right, reported failed, or silently wrong?

    .venv/bin/python bench/calibrate_sweep.py --out /tmp/calib-sweep [--seeds 0:30] [--family textured,plain-people]
        [--jobs 1] [--frames 10] [--fps 10] [--timeout 600] [--calib-config FILE] [--keep-rigs] [--retry-errors]
        [--rigs DIR]   (rendered rigs shared between sweeps of different code versions)

Per (family, seed): `spark synth --scene random --seed S --cams 8` at 640x480, Kinect v1 noise, *no extrinsics in
rig.yaml* (--no-rig-poses: calibrate starts from nothing), then `spark calibrate` in a subprocess (a crash or a
hang in one seed is an error row, not a lost sweep; --timeout per seed). The calibrated world is the reference
camera's frame, so poses are compared relative to the reference camera with gt/poses.npz (frame 0). A camera is
  ok        <= 0.1 deg and <= 5 mm from the truth
  failed    listed under report.failed (reported, left out)
  wrong     > 1 deg or > 5 cm and not reported: silently wrong (the number that must be 0)
  off       placed, not reported, between ok and wrong
and a seed succeeds when every camera is ok. Families (every other choice is drawn from the seed):
  textured      textured walls and furniture, walkers or not
  plain-people  plain (smooth, low-contrast) surfaces everywhere, 1-2 people walking
Per-seed rows are cached in OUT/rows/<family>-seed<S>.json (a rerun skips done seeds, whatever the calibrate
code: give each code version its own OUT; --retry-errors redoes error rows); OUT/sweep.json, sweep.md (table)
and sweep.png (time and outcome per seed) are rewritten at the end.
Times: calibrate's own total (report timing, the <= 15 s target), the subprocess wall time (+ ~3 s of imports),
and synth's wall time. This machine is shared: timings are noisy.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spark_cli.geometry import se3  # noqa: E402
from spark_cli.io.atomic import atomic_file  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402

FAMILIES = {
    "textured": ["--texture", "textured"],
    "plain-people": ["--texture", "plain", "--people", "walking"],
}
OK_DEG, OK_M = 0.1, 0.005
WRONG_DEG, WRONG_M = 1.0, 0.05


def parse_seeds(spec: str) -> list[int]:
    """'0:30' (B exclusive), '3,7,9' or '12'."""
    if ":" in spec:
        a, b = spec.split(":")
        return list(range(int(a), int(b)))
    return [int(s) for s in spec.split(",") if s.strip()]


def _spark(args: list[str], timeout: float) -> tuple[subprocess.CompletedProcess | None, float]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "spark_cli.cli", *args], capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - t0
    return p, time.perf_counter() - t0


def _last_line(p: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in (p.stderr or "").splitlines() + (p.stdout or "").splitlines() if ln.strip() and "%|" not in ln]
    err = [ln for ln in lines if "error" in ln.lower() or "Error" in ln]
    return (err or lines or [f"exit {p.returncode}"])[-1][-300:]


def classify(ex: dict, gt: np.ndarray, ids: list[str]) -> dict:
    """Per camera outcome from an extrinsics document `ex` (as written by spark calibrate) and gt poses (N,4,4)."""
    rep = ex.get("report", {})
    failed = rep.get("failed", {})
    ref = rep.get("reference", ids[0])
    placed = {c: np.asarray(ex["T_world_cam"][c], float) for c in ex.get("cameras", [])}
    G = {c: gt[i] for i, c in enumerate(ids)}
    cams = {}
    for c in ids:
        if c in failed:
            cams[c] = {"outcome": "failed", "reason": failed[c]}
            continue
        if c not in placed or ref not in placed:
            cams[c] = {"outcome": "failed", "reason": "missing from the extrinsics file"}
            continue
        rel = se3.inverse(placed[ref]) @ placed[c]
        rel_gt = se3.inverse(G[ref]) @ G[c]
        r, t = se3.pose_error(rel, rel_gt)
        r, t = float(r), float(t)
        outcome = "ok" if (r <= OK_DEG and t <= OK_M) else ("wrong" if (r > WRONG_DEG or t > WRONG_M) else "off")
        cams[c] = {"outcome": outcome, "rot_deg": round(r, 4), "trans_mm": round(1000 * t, 2), "prior": rep.get("cameras", {}).get(c, {}).get("prior", ""),
                   "uncertain": c in rep.get("uncertain", {})}
    # a wrong camera that calibrate flags 'uncertain' (report + event + spark fuse warning) is reported, not silent
    for v in cams.values():
        if v["outcome"] == "wrong" and v.get("uncertain"):
            v["outcome"] = "wrong-flagged"
    count = {k: sum(v["outcome"] == k for v in cams.values()) for k in ("ok", "off", "failed", "wrong", "wrong-flagged")}
    errs = [v for v in cams.values() if "rot_deg" in v and v is not cams.get(ref)]
    return {
        "success": count["ok"] == len(ids),
        **{f"n_{k.replace('-', '_')}": n for k, n in count.items()},
        "n_uncertain": sum(bool(v.get("uncertain")) for v in cams.values()),
        "max_rot_deg": max((v["rot_deg"] for v in errs), default=None),
        "max_trans_mm": max((v["trans_mm"] for v in errs), default=None),
        "cameras": cams,
    }


def run_seed(family: str, seed: int, args) -> dict:
    """One row; never raises (an exception becomes the row's error)."""
    row = {"family": family, "seed": seed, "error": None}
    shared = args.rigs is not None
    rig = (args.rigs if shared else Path(args.out) / "rigs") / f"{family}-seed{seed}"
    try:
        if not (rig / "rig.yaml").is_file():
            # rendered under a temporary name and renamed: a sweep beside this one never reads a half-rendered rig
            tmp = rig.with_name(f".{rig.name}.{os.getpid()}")
            rig.parent.mkdir(parents=True, exist_ok=True)
            cmd = ["synth", str(tmp), "--scene", "random", "--seed", str(seed), "--cams", str(args.cams), "--frames", str(args.frames),
                   "--fps", str(args.fps), "--width", "640", "--height", "480", "--noise", "kinect", "--no-rig-poses", "--overwrite",
                   *FAMILIES[family]]
            p, row["synth_s"] = _spark(cmd, args.timeout)
            if p is None or p.returncode != 0:
                row["error"] = "synth: " + ("timeout" if p is None else _last_line(p))
                shutil.rmtree(tmp, ignore_errors=True)
                return row
            try:
                tmp.rename(rig)
            except OSError:  # another sweep rendered the same seed first: the two renders are identical
                shutil.rmtree(tmp, ignore_errors=True)
        scene = json.loads((rig / "gt" / "scene.json").read_text())
        row["scene"] = {k: scene[k] for k in ("shape", "layout", "texture", "symmetric")} | {
            "room_m": scene["room_m"], "people": len(scene["people"]), "furniture": len(scene["furniture"])}
        out = (Path(args.out) / "calib" / f"{family}-seed{seed}.json") if shared else rig / "calib" / "extrinsics.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            out.unlink()
        cmd = ["calibrate", str(rig), "--out", str(out), "--no-progress"] + (["--config", str(args.calib_config)] if args.calib_config else [])
        p, row["wall_s"] = _spark(cmd, args.timeout)
        if p is None:
            row["error"] = f"calibrate: timeout after {args.timeout:g} s"
            return row
        ids = [c["id"] for c in yaml.safe_load((rig / "rig.yaml").read_text())["cameras"]]
        if p.returncode == 2 and "only the reference camera could be calibrated" in p.stderr:
            # calibrate refused to write anything: every other camera reported failed (an outcome, not an error)
            ex = {"cameras": [ids[0]], "T_world_cam": {ids[0]: np.eye(4).tolist()},
                  "report": {"reference": ids[0], "failed": {c: _last_line(p) for c in ids[1:]}}}
            row.update(classify(ex, GroundTruth(rig).poses(ids)[0], ids), time_s=None, notes=["calibrate exited: " + _last_line(p)])
            return row
        if p.returncode != 0 or not out.is_file():
            row["error"] = "calibrate: " + _last_line(p)
            return row
        ex = json.loads(out.read_text())
        row.update(classify(ex, GroundTruth(rig).poses(ids)[0], ids))
        t = ex.get("report", {}).get("timing", {})
        row["time_s"] = t.get("total_s")
        row["cpu_s"] = t.get("cpu_s")
        row["notes"] = ex.get("report", {}).get("notes", [])
    except Exception as e:  # a bug in one seed must not lose the sweep
        row["error"] = f"{type(e).__name__}: {e}"
    finally:
        if not (args.keep_rigs or shared) and row.get("error") is None and rig.exists():
            shutil.rmtree(rig, ignore_errors=True)
    return row


def _outcome(r: dict) -> str:
    if r.get("error"):
        return "error"
    if r["n_wrong"]:
        return "silently wrong"
    if r.get("n_wrong_flagged"):
        return "wrong, flagged"
    if r["success"]:
        return "success"
    return "reported failed" if r["n_failed"] and not r["n_off"] else "inaccurate"


def summarize(rows: list[dict]) -> dict:
    out = {}
    for fam in sorted({r["family"] for r in rows}):
        rs = [r for r in rows if r["family"] == fam]
        done = [r for r in rs if not r.get("error")]
        times = [r["time_s"] for r in done if r.get("time_s") is not None]
        cpus = [r["cpu_s"] for r in done if r.get("cpu_s") is not None]
        out[fam] = {
            "seeds": len(rs), "errors": len(rs) - len(done), "timeouts": sum("timeout" in (r.get("error") or "") for r in rs),
            "success": sum(r["success"] for r in done), "success_pct": round(100 * sum(r["success"] for r in done) / max(len(rs), 1), 1),
            "seeds_silently_wrong": sum(r["n_wrong"] > 0 for r in done), "cams_silently_wrong": sum(r["n_wrong"] for r in done),
            "cams_reported_failed": sum(r["n_failed"] for r in done), "cams_off": sum(r["n_off"] for r in done),
            "time_median_s": round(float(np.median(times)), 2) if times else None, "time_max_s": round(max(times), 2) if times else None,
            "seeds_over_15s": sum(t > 15 for t in times),
            "cams_uncertain": sum(r.get("n_uncertain", 0) for r in done),
            "cams_wrong_flagged": sum(r.get("n_wrong_flagged", 0) for r in done),
            "cpu_median_s": round(float(np.median(cpus)), 2) if cpus else None, "cpu_max_s": round(max(cpus), 2) if cpus else None,
        }
    return out


def _secs(v) -> str:
    return "-" if v is None else f"{v:.1f}"  # synth: '-' = the rig was rendered by an earlier (interrupted) run


def markdown(rows: list[dict], summary: dict, command: str) -> str:
    lines = [f"`{command}`", "", "| family | seeds | success | seeds silently wrong | cams silently wrong | cams reported failed | cams off | errors (timeouts) | median s | max s | > 15 s | cams flagged uncertain (of them wrong) | CPU s median / max |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, s in summary.items():
        lines.append(f"| {fam} | {s['seeds']} | {s['success']} ({s['success_pct']:g}%) | {s['seeds_silently_wrong']} | {s['cams_silently_wrong']} | "
                     f"{s['cams_reported_failed']} | {s['cams_off']} | {s['errors']} ({s['timeouts']}) | {s['time_median_s']} | {s['time_max_s']} | {s['seeds_over_15s']} | "
                     f"{s.get('cams_uncertain', 0)} ({s.get('cams_wrong_flagged', 0)}) | {s.get('cpu_median_s')} / {s.get('cpu_max_s')} |")
    lines += ["", "| family | seed | scene | outcome | ok/off/failed/wrong | max err deg / mm | calibrate s | synth s | detail |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["family"], r["seed"])):
        sc = r.get("scene", {})
        desc = f"{sc.get('shape', '?')} {sc.get('layout', '?')} {sc.get('texture', '?')}{' sym' if sc.get('symmetric') else ''} p{sc.get('people', '?')} f{sc.get('furniture', '?')}"
        if r.get("error"):
            lines.append(f"| {r['family']} | {r['seed']} | {desc} | error | | | | {_secs(r.get('synth_s'))} | {r['error'][:120]} |")
            continue
        wrong = [f"{c} {v['rot_deg']:.1f}deg/{v['trans_mm']:.0f}mm" for c, v in r["cameras"].items() if v["outcome"] == "wrong"]
        flagged = [f"{c} {v['rot_deg']:.1f}deg/{v['trans_mm']:.0f}mm" for c, v in r["cameras"].items() if v["outcome"] == "wrong-flagged"]
        failed = [c for c, v in r["cameras"].items() if v["outcome"] == "failed"]
        detail = "; ".join(([f"wrong: {', '.join(wrong)}"] if wrong else []) + ([f"wrong, flagged uncertain: {', '.join(flagged)}"] if flagged else [])
                           + ([f"failed: {', '.join(failed)}"] if failed else []))
        me = f"{r['max_rot_deg']:.3f} / {r['max_trans_mm']:.1f}" if r["max_rot_deg"] is not None else "-"
        lines.append(f"| {r['family']} | {r['seed']} | {desc} | {_outcome(r)} | {r['n_ok']}/{r['n_off']}/{r['n_failed']}/{r['n_wrong']} | {me} | "
                     f"{_secs(r.get('time_s'))} | {_secs(r.get('synth_s'))} | {detail} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"success": "tab:green", "reported failed": "tab:blue", "inaccurate": "tab:orange", "silently wrong": "tab:red", "wrong, flagged": "tab:purple", "error": "black"}
    fams = sorted({r["family"] for r in rows})
    fig, axes = plt.subplots(len(fams), 1, figsize=(max(6, 0.3 * max(len(rows), 20)), 2.8 * len(fams)), squeeze=False)
    for ax, fam in zip(axes[:, 0], fams):
        rs = sorted([r for r in rows if r["family"] == fam], key=lambda r: r["seed"])
        x = np.arange(len(rs))
        t = [r.get("time_s") or r.get("wall_s") or 0 for r in rs]
        ax.bar(x, t, color=[colors[_outcome(r)] for r in rs])
        ax.axhline(15, color="grey", ls="--", lw=1)  # the <= 15 s target
        if max(t, default=0) > 150:
            ax.set_yscale("log")
        ax.set_xticks(x, [str(r["seed"]) for r in rs], fontsize=7)
        ax.set_ylabel("calibrate s")
        ax.set_title(fam, fontsize=10)
    axes[-1, 0].set_xlabel("seed")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colors.values()]
    fig.legend(handles, list(colors), loc="upper right", fontsize=8, ncol=len(colors))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="work and result folder")
    ap.add_argument("--seeds", default="0:30", help="A:B (B exclusive) or a,b,c [0:30]")
    ap.add_argument("--family", default=",".join(FAMILIES), help=f"comma-separated: {', '.join(FAMILIES)} [all]")
    ap.add_argument("--jobs", type=int, default=1, help="seeds in parallel (each calibrate is a process) [1]")
    ap.add_argument("--cams", type=int, default=8)
    ap.add_argument("--frames", type=int, default=10, help="synthesized frames per seed [10]")
    ap.add_argument("--fps", type=float, default=10.0, help="frame rate: walkers move 5-10 cm per frame at 10 [10]")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per synth or calibrate call [600]")
    ap.add_argument("--calib-config", type=Path, default=None, help="config YAML passed to spark calibrate --config")
    ap.add_argument("--rigs", type=Path, default=None,
                    help="render rigs into (and reuse them from) this folder, shared between sweeps; calibrate writes under OUT/calib")
    ap.add_argument("--keep-rigs", action="store_true", help="keep the rendered rigs (~60 MB each) under OUT/rigs")
    ap.add_argument("--retry-errors", action="store_true", help="redo cached rows that hold an error")
    args = ap.parse_args()
    fams = [f.strip() for f in args.family.split(",") if f.strip()]
    for f in fams:
        if f not in FAMILIES:
            ap.error(f"unknown family {f!r} (choose {', '.join(FAMILIES)})")
    seeds = parse_seeds(args.seeds)
    rows_dir = args.out / "rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    rows, todo = [], []
    for fam in fams:
        for s in seeds:
            p = rows_dir / f"{fam}-seed{s}.json"
            if p.is_file():
                r = json.loads(p.read_text())
                if not (args.retry_errors and r.get("error")):
                    rows.append(r)
                    continue
            todo.append((fam, s))
    with cf.ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool, tqdm(total=len(todo), desc="calibrate sweep", unit="seed") as bar:
        futs = {pool.submit(run_seed, fam, s, args): (fam, s) for fam, s in todo}
        for fut in cf.as_completed(futs):
            r = fut.result()
            with atomic_file(rows_dir / f"{r['family']}-seed{r['seed']}.json") as tmp:
                tmp.write_text(json.dumps(r, indent=1))
            rows.append(r)
            bar.set_postfix_str(f"{r['family']} {r['seed']}: {_outcome(r)}")
            bar.update(1)
    command = "bench/calibrate_sweep.py " + " ".join(sys.argv[1:])
    summary = summarize(rows)
    doc = {"command": command, "criteria": {"ok": f"<= {OK_DEG} deg and <= {1000 * OK_M:g} mm", "wrong": f"> {WRONG_DEG} deg or > {1000 * WRONG_M:g} mm, not reported"},
           "summary": summary, "rows": sorted(rows, key=lambda r: (r["family"], r["seed"]))}
    with atomic_file(args.out / "sweep.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1))
    md = markdown(rows, summary, command)
    with atomic_file(args.out / "sweep.md") as tmp:
        tmp.write_text(md)
    plot(rows, args.out / "sweep.png")
    print("\n".join(md.splitlines()[: 4 + len(summary)]))
    print(f"wrote {args.out / 'sweep.json'}, sweep.md, sweep.png")


if __name__ == "__main__":
    main()
