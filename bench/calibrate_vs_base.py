"""Benchmark: `spark calibrate` of this tree against another tree (e.g. `git archive <commit>` of main) on rendered rigs,
back to back per rig (the order alternates, so that the load of a shared machine hits both alike), and whether the
two wrote the same extrinsics file bit for bit (poses and report; only report.timing may differ).

    git archive 59fbc2b | tar -x -C /tmp/base
    PYTHONPATH=. .venv/bin/python bench/calibrate_vs_base.py --base /tmp/base --rigs /work/rigs \
        --names plain-people-seed0,plain-people-seed4,textured-seed11 [--out /tmp/cvb] [--json out.json]

--paired: both trees at the same time, each pinned to one of the two cores (taskset; cores swapped from rig to rig;
OMP / OpenBLAS / MKL on one thread), so that the load of a shared machine hits both alike (run it twice, or list a rig
twice, to have each tree on each core).

Per rig: CPU seconds of calibrate (`report.timing.cpu_s`, all threads) and of the whole process (user + sys,
imports included) of each tree, the ratio this / base, and IDENTICAL / DIFFERENT. A speed-up that is meant to change
nothing must print IDENTICAL on every rig. Where DIFFERENT: the largest difference of a camera's pose between the two
(deg / mm, over the cameras both wrote) and whether the outcome changed: the cameras written, failed or uncertain, or
how each was placed (report.cameras[*].prior / candidate). A speed-up that changes the floating-point order may print DIFFERENT,
but then with the same outcome and pose differences far below the accuracy (<< 0.01 deg / 0.1 mm); it also lists
the fields that differ with their largest relative difference.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]


def _cmd(tree: Path, rig: Path, out: Path) -> tuple[list, dict]:
    return ([sys.executable, "-m", "spark_cli.cli", "calibrate", str(rig), "--out", str(out), "--no-progress"],
            dict(os.environ, PYTHONPATH=str(tree)))


def _result(out: Path, process_s: float) -> dict:
    doc = json.loads(out.read_text())
    cpu = doc["report"].pop("timing")["cpu_s"]
    return {"cpu_s": cpu, "process_s": process_s, "doc": doc}


def run(tree: Path, rig: Path, out: Path) -> dict:
    """calibrate `rig` with the spark_cli of `tree` into `out`: CPU seconds (report, process) and the file minus timing."""
    cmd, env = _cmd(tree, rig, out)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return _result(out, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))


def run_paired(trees: dict, rig: Path, outs: dict, cores: dict) -> dict:
    """Both trees at the same time, each pinned to one core (taskset) with one thread per library: the machine's
    load, whatever it is, hits both alike (process CPU seconds per child from os.wait4)."""
    procs = {}
    for side in trees:
        cmd, env = _cmd(trees[side], rig, outs[side])
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        procs[side] = subprocess.Popen(["taskset", "-c", str(cores[side])] + cmd, cwd=trees[side], env=env,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    used = {}
    for side, p in procs.items():
        _, status, ru = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            raise SystemExit(f"{side} calibrate failed on {rig}")
        used[side] = ru.ru_utime + ru.ru_stime
    return {side: _result(outs[side], used[side]) for side in trees}


def pose_diff(a: dict, b: dict) -> tuple[float, float]:
    """Largest rotation (deg) and translation (mm) difference between the poses of the cameras both files hold."""
    rot, tr = 0.0, 0.0
    for c in set(a["T_world_cam"]) & set(b["T_world_cam"]):
        A, B = np.asarray(a["T_world_cam"][c]), np.asarray(b["T_world_cam"][c])
        if np.array_equal(A, B):
            continue
        # the rotation vector's length, not arccos((trace - 1) / 2): the written rotations are orthonormal to ~3e-7
        # only, which arccos near 1 turns into ~0.01 deg
        rot = max(rot, float(np.degrees(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude())))
        tr = max(tr, 1000 * float(np.linalg.norm(A[:3, 3] - B[:3, 3])))
    return rot, tr


def field_diffs(a, b, path: str = "") -> dict:
    """Leaf fields (by name) where the two files differ, with the largest relative difference where both are numbers."""
    out: dict = {}
    if isinstance(a, dict) and isinstance(b, dict):
        for k in set(a) | set(b):
            for f, v in field_diffs(a.get(k), b.get(k), k).items():
                out[f] = max(out.get(f, 0.0), v)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for x, y in zip(a, b):
            for f, v in field_diffs(x, y, path).items():
                out[f] = max(out.get(f, 0.0), v)
    elif a != b:
        num = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b))
        out[path] = abs(a - b) / max(abs(a), abs(b), 1e-300) if num else float("inf")
    return out


def outcome(doc: dict) -> tuple:
    """What a user acts on: the cameras written, failed and uncertain, and how each camera was placed."""
    rep = doc["report"]
    cams = rep.get("cameras", {})
    placed = tuple(sorted((c, str(v.get("prior")), str(v.get("candidate"))) for c, v in cams.items()))
    return (tuple(sorted(doc["T_world_cam"])), tuple(sorted(rep.get("failed", {}))), tuple(sorted(rep.get("uncertain", {}))), placed)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="tree of the base version (a checkout with spark_cli/)")
    ap.add_argument("--tree", type=Path, default=REPO, help="tree of this version [this checkout]")
    ap.add_argument("--rigs", type=Path, required=True, help="folder of rendered rigs")
    ap.add_argument("--names", required=True, help="comma-separated rig folder names")
    ap.add_argument("--out", type=Path, default=Path("/tmp/calibrate_vs_base"))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--paired", action="store_true",
                    help="run both trees at the same time, pinned to cores 0 and 1 (then swapped on the next rig), one thread each")
    a = ap.parse_args(argv)
    trees = {"base": a.base.resolve(), "this": a.tree.resolve()}
    rows = []
    print(f"{'rig':<22}{'base cpu':>10}{'this cpu':>10}{'ratio':>7}{'base proc':>11}{'this proc':>11}  result")
    for i, name in enumerate(n for n in a.names.split(",") if n):
        res = {}
        outs = {side: a.out / side / f"{name}.json" for side in trees}
        for side in trees:
            (a.out / side).mkdir(parents=True, exist_ok=True)
        if a.paired:
            res = run_paired(trees, a.rigs / name, outs, {"base": i % 2, "this": 1 - i % 2})
        else:
            for side in (("base", "this") if i % 2 == 0 else ("this", "base")):
                res[side] = run(trees[side], a.rigs / name, outs[side])
        same = res["base"]["doc"] == res["this"]["doc"]
        row = {"rig": name, "identical": same, **{f"{s}_{k}": res[s][k] for s in res for k in ("cpu_s", "process_s")}}
        verdict = "IDENTICAL"
        if not same:
            row["max_rot_deg"], row["max_t_mm"] = pose_diff(res["base"]["doc"], res["this"]["doc"])
            row["same_outcome"] = outcome(res["base"]["doc"]) == outcome(res["this"]["doc"])
            row["fields"] = field_diffs(res["base"]["doc"], res["this"]["doc"])
            poses = ("poses bit-identical" if "T_world_cam" not in str(row["fields"]) and not (row["max_rot_deg"] or row["max_t_mm"])
                     else f"poses <= {row['max_rot_deg']:.2g} deg / {row['max_t_mm']:.2g} mm")
            fields = ", ".join(f"{f} {v:.1g}" for f, v in sorted(row["fields"].items()))
            verdict = (f"DIFFERENT: {poses}, {'same outcome' if row['same_outcome'] else 'OUTCOME CHANGED (placed / failed / uncertain)'}"
                       f" (fields differing, max relative: {fields})")
        rows.append(row)
        print(f"{name:<22}{row['base_cpu_s']:>10.2f}{row['this_cpu_s']:>10.2f}{row['this_cpu_s'] / row['base_cpu_s']:>7.2f}"
              f"{row['base_process_s']:>11.2f}{row['this_process_s']:>11.2f}  {verdict}", flush=True)
    tb, tt = sum(r["base_cpu_s"] for r in rows), sum(r["this_cpu_s"] for r in rows)
    print(f"{'all':<22}{tb:>10.2f}{tt:>10.2f}{tt / max(tb, 1e-9):>7.2f}  identical {sum(r['identical'] for r in rows)} / {len(rows)}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
