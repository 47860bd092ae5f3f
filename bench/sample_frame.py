"""What the one-frame diagnostics (bench/visibility.py, bench/egeom_association.py) share: `--rig` / `--frame`,
the eval config, and that frame read with its ground truth."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spark_cli.config import SparkConfig  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402
from spark_cli.rig.reader import RigReader  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def one_frame(doc: str, argv=None):
    """(args, eval config, reader, frame, ground truth) of `--rig` (default: the bundled sample) at `--frame`."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=Path, default=REPO / "data/samples/dynamic8")
    ap.add_argument("--frame", type=int, default=0)
    args = ap.parse_args(argv)
    reader = RigReader(args.rig, frames=slice(args.frame, args.frame + 1))
    return args, SparkConfig().eval, reader, reader[0], GroundTruth(args.rig)
