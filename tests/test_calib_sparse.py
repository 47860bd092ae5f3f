"""GMAC on a sparse 4-camera ring (90 deg apart) in a rectangular room: the depth alone also lines up under
90/180-degree turns there, so every camera must come out within tolerance of the exact gt or be reported
failed -- never a wrong pose reported as calibrated. And an online bump is blamed on the bumped camera only."""

from __future__ import annotations

import shutil

import pytest

from spark_cli.calib.photometric import pair_ncc
from spark_cli.calib.runner import calibrate
from spark_cli.config import CalibConfig, SynthConfig
from spark_cli.geometry import se3
from spark_cli.rig.format import load_rig, save_rig
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate

BUMP_CAM, BUMP_FRAME, FRAMES = 2, 4, 9


@pytest.fixture(scope="module")
def ring4(tmp_path_factory):
    """The failing case of the old code: 4 cameras, rig.yaml 5 deg / 10 cm off, cam02 bumped 3 deg / 5 cm."""
    out = tmp_path_factory.mktemp("calib4") / "rig"
    cfg = SynthConfig(scene="dynamic", cams=4, frames=FRAMES, width=320, height=240, noise="kinect", seed=0, perturb="5deg,10cm",
                      bump=f"{BUMP_CAM}@{BUMP_FRAME}:3deg,5cm", color_format="jpg")
    return generate(out, cfg, progress=False)


def cfg4(**kw) -> CalibConfig:
    # Fewer Open3D RANSAC hypotheses than the default keeps the test fast; the guards are the same.
    return CalibConfig(**{"frames": 1, "dense_frames": 1, "geo_ransac_iterations": 8000, "geo_hypotheses": 2, **kw})


def per_camera_errors(ex, root, t: int) -> dict[str, tuple[float, float]]:
    """Rotation (deg) / translation (m) error of each calibrated camera relative to the reference, frame t."""
    gt = GroundTruth(root).poses(ex.cam_ids)[t]
    poses = ex.poses if ex.series is None else ex.series[ex.frames.index(t)]
    r, d = se3.pose_error(se3.relative_to(poses, 0), se3.relative_to(gt, 0))
    return {c: (float(r[k]), float(d[k])) for k, c in enumerate(ex.cam_ids)}


def test_colors_tell_a_true_overlap_from_a_look_alike(ring4):
    """Right relative pose: the overlapping points look alike (high NCC). The same geometry with another camera's
    image (what a symmetric registration amounts to: right-looking depth, other wall) does not."""
    fr = RigReader(ring4)[0]
    gt = GroundTruth(ring4).poses()[0]
    T01 = se3.inverse(gt[0]) @ gt[1]
    good = pair_ncc(fr, T01, 0, 1, step=2)
    assert good.overlap > 1000 and good.ncc > 0.3, good
    fr.color[1] = fr.color[3]  # cam01's depth, cam03's colors
    bad = pair_ncc(fr, T01, 0, 1, step=2)
    assert bad.ncc < 0.15, bad


def check_right_or_reported(ex, root):
    ids = [f"cam{i:02d}" for i in range(4)]
    assert sorted(ex.cam_ids + list(ex.report["failed"])) == ids
    for c, (r, t) in per_camera_errors(ex, root, 0).items():
        assert r < 1.0 and t < 0.03, (c, r, t, ex.report["cameras"][c])  # a calibrated camera is right
    for c, why in ex.report["failed"].items():
        assert why and c not in ex.cam_ids  # a failed one is left out, with the reason


def test_sparse_ring_from_nothing_is_right_or_reported(ring4, tmp_path):
    """No rig.yaml poses: keypoints fail at 90 deg, the depth-only fallback finds the room's look-alikes (the old
    code returned cam01-03 90/180/90 deg wrong with 2-3 mm residuals). The verification rejects them: reported."""
    bare = tmp_path / "rig"
    shutil.copytree(ring4, bare)
    spec = load_rig(bare)
    for c in spec.cameras:
        c.T_world_cam = None
    save_rig(spec, bare)
    ex = calibrate(RigReader(bare, frames=slice(0, BUMP_FRAME)), cfg4(prior="auto"), progress=False)
    check_right_or_reported(ex, bare)
    assert all("verification" in why or "ambiguous" in why or "no prior proposed" in why for why in ex.report["failed"].values()), ex.report["failed"]


def test_sparse_ring_auto_with_outdated_rig_yaml(ring4):
    """With rig.yaml (5 deg / 10 cm off) the rig.yaml candidates are polished, verified and refined."""
    ex = calibrate(RigReader(ring4, frames=slice(0, BUMP_FRAME)), cfg4(prior="auto"), progress=False)
    check_right_or_reported(ex, ring4)
    assert len(ex.cam_ids) == 4 and any("prior: rig poses for" in n for n in ex.report["notes"]), ex.report["notes"]
    for c, (r, t) in per_camera_errors(ex, ring4, 0).items():
        assert r < 0.15 and t < 0.01, (c, r, t)  # from 5 deg / 10 cm off to the claim (0.13 deg), not "< 1 deg"; measured <= 0.12 deg / 7.1 mm (4 cams 320x240)


def test_sparse_ring_rig_prior_online_bump(ring4):
    ex = calibrate(RigReader(ring4), cfg4(prior="rig"), online=True, progress=False)
    assert ex.cam_ids == [f"cam{i:02d}" for i in range(4)], ex.report["failed"]
    moved = [(e["camera"], e["frame"]) for e in ex.report["events"] if e["event"] == "moved"]
    assert moved == [(f"cam{BUMP_CAM:02d}", BUMP_FRAME)], ex.report["events"]  # not its neighbours
    # Refined from 5 deg / 10 cm off (rig.yaml) before the bump, and every camera right after it.
    for t in (BUMP_FRAME - 1, FRAMES - 1):
        for c, (r, d) in per_camera_errors(ex, ring4, t).items():
            assert r < 0.2 and d < 0.012, (t, c, r, d)
