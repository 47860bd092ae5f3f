"""Time and accuracy of `spark calibrate` from nothing (no rig.yaml extrinsics) on 8 x VGA synth rigs.

    PYTHONPATH=. python bench/calibrate_nothing.py --out /tmp/bench_cal [--seeds 0,1] [--plain-seeds 2] [--cams 8]

Per rig: seconds (calibrate only, rig already rendered), cameras placed / reported failed, and the cameras
*silently wrong* (placed > 1 deg or > 5 cm from gt): the number that must stay 0. `--plain-seeds` renders the
`dynamic` scene (walking person) and replaces every color image by flat gray: no texture at all.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from calib_scenes import make_plain  # noqa: E402

from spark_cli.calib.runner import calibrate  # noqa: E402
from spark_cli.config import CalibConfig, SynthConfig  # noqa: E402
from spark_cli.geometry import se3  # noqa: E402
from spark_cli.rig.format import load_rig, save_rig  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402
from spark_cli.rig.reader import RigReader  # noqa: E402
from spark_cli.synth import generate  # noqa: E402


def rig(out: Path, scene: str, seed: int, cams: int, plain: bool) -> Path:
    root = out / f"{scene}{'-plain' if plain else ''}-s{seed}"
    if not root.exists():
        generate(root, SynthConfig(scene=scene, cams=cams, frames=4 if scene == "dynamic" else 2, width=640, height=480, seed=seed), progress=False)
        spec = load_rig(root)
        for c in spec.cameras:
            c.T_world_cam = None
        save_rig(spec, root)
        if plain:
            make_plain(root)
    return root


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/bench_cal")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--plain-seeds", default="2")
    ap.add_argument("--cams", type=int, default=8)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [("structured", int(s), False) for s in a.seeds.split(",") if s] + [("dynamic", int(s), True) for s in a.plain_seeds.split(",") if s]
    print(f"{'rig':<24}{'s':>7}{'placed':>8}{'failed':>8}{'silent':>8}{'max deg':>9}{'max mm':>8}")
    for scene, seed, plain in runs:
        root = rig(out, scene, seed, a.cams, plain)
        t = time.perf_counter()
        ex = calibrate(RigReader(root), CalibConfig(), progress=False)
        dt = time.perf_counter() - t
        gt = GroundTruth(root).poses(ex.cam_ids)[0]
        r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
        silent = int(((r > 1.0) | (d > 0.05)).sum())
        print(f"{root.name:<24}{dt:>7.1f}{len(ex.cam_ids):>8d}{len(ex.report['failed']):>8d}{silent:>8d}{r.max():>9.3f}{1000 * d.max():>8.1f}")
        for c, why in ex.report["failed"].items():
            print(f"    failed {c}: {why[:150]}")


if __name__ == "__main__":
    main()
