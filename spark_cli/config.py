"""Every knob of SPARK in one typed config with defaults; configs/default.yaml mirrors it.

`load_config(path, overrides)` reads YAML (unknown keys and wrong types are errors naming the file),
then applies command-line overrides given as {"section.key": value}. Every value set is checked against
RULES (bottom of this file): numbers must be finite and, unless a rule says otherwise, non-negative; strings
with a fixed set of meanings must be one of them. The error names the file or the command-line option.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from spark_cli.errors import SparkError
from spark_cli.validate import number, read_text


@dataclass
class ReaderConfig:
    prefetch: int = 3  # frames decoded ahead of compute
    threads: int = 4  # image decoding threads
    summary_frames: int = 3  # frames `spark info` samples for depth statistics (first, middle, last ...)


@dataclass
class SynthConfig:
    scene: str = "structured"  # structured | complex | dynamic | random (a room family drawn from the seed)
    cams: int = 8
    frames: int = 10
    width: int = 640
    height: int = 480
    fps: float = 30.0
    noise: str = "kinect"  # none | kinect | realsense | kinect-steps | stereo | multipath (docs/synthetic.md)
    seed: int = 0
    perturb: str = ""  # "5deg,10cm": rig.yaml extrinsics disturbed by that much
    bump: str = ""  # "3@40:2deg,5cm": camera 3 moves at frame 40; several ';'-separated
    depth_scale: float = 1000.0  # depth PNG units per metre (1000: 1 mm steps)
    color_format: str = "png"  # png | jpg | npy (color images; jpg keeps samples small; npy = raw container, docs/live.md)
    depth_format: str = "png"  # png | npy (raw uint16 container: ~10x faster to read, ~2.5x the disk)
    jpeg_quality: int = 92  # 1-100, when color_format is jpg
    png_compression: int = 1  # zlib level 0-9 of the PNGs (speed vs size; fixed => byte-identical output)
    flying: float = 0.3  # probability that a depth-edge pixel becomes a flying pixel (all models but stereo, which fattens edges)
    threads: int = 4  # image-encoding threads (overlap with rendering)
    rig_poses: bool = True  # write T_world_cam into rig.yaml (false: extrinsics unknown, calibration starts from nothing)
    # scene random (synth/random_scene.py): each choice is drawn from the seed unless forced here
    random_shape: str = "any"  # any | box | L | open (one wall missing)
    random_texture: str = "any"  # any | plain (smooth, low-contrast everywhere) | mixed (plain walls) | textured
    random_layout: str = "any"  # any | ring | arc | facing (two opposite walls) | corners (ceiling height)
    random_people: str = "any"  # any | none | walking (1-2 walkers)
    random_symmetric: str = "any"  # any | yes (a bare, possibly square box) | no
    random_cams: int = 0  # cameras; 0 = drawn from the seed (4-16); `spark synth --cams N --scene random` sets it


@dataclass
class FuseConfig:
    device: str = "auto"  # auto | cpu | cuda
    # Measurement confidence, Eq. 10 (see docs/fusion.md for units and normalization).
    alpha: float = 0.5  # weight of the gradient term (C is divided by alpha + gamma so it lies in [0,1])
    beta: float = 0.5  # scale of G, G = |grad z| * f / z (dimensionless: tan of the surface slant)
    gamma: float = 1.0  # weight of the local-consistency term
    delta: float = 1.0  # scale of sigma_local, per sigma_unit (1 per cm: 1 cm of excess scatter halves the term)
    tau: float = 0.6  # confidence gate, Eq. 14
    # sigma_local = max(0, s - sigma_allow) / sigma_unit, s = local RMS depth scatter in metres (absolute, not
    # relative to the noise model): far, noisy measurements get low C and are gated (flat: s > 2 cm; 60 deg: > 1.1 cm).
    sigma_unit: float = 0.01  # metres (delta is per cm)
    sigma_allow: float = 0.005  # metres of local scatter that cost nothing (Kinect v1 noise up to ~2 m)
    max_depth: float = 0.0  # metres; measurements farther are dropped before fusion (0 = keep the sensor's range)
    # Depth estimate D^r (Eq. 13's preprocessing): the mean of the largest window (radius 1..filter_radius) whose
    # scatter the sensor model explains (RMS <= filter_kappa * sigma_z) with >= filter_fill of its pixels valid.
    filter_radius: int = 3  # pixels (3: windows up to 7x7, noise / 6 on a plane)
    filter_kappa: float = 1.5  # sensor sigmas of window scatter still explained by the noise model
    filter_fill: float = 0.4  # least share of valid pixels in a window (Kinect holes at grazing incidence)
    # Sensor noise model sigma_z(z) = noise_a + noise_b * (z - noise_z0)^2, metres (Kinect v1, Nguyen 2012).
    noise_a: float = 0.0012  # metres
    noise_b: float = 0.0019  # 1/metres
    noise_z0: float = 0.4  # metres
    # Association / visibility (Eq. 11-12): depths agree within tol = assoc_min + assoc_sigmas * sigma_z(z)
    # + assoc_slope * (depth change per pixel of the target camera), metres.
    assoc_min: float = 0.01  # metres (covers small extrinsic error)
    assoc_sigmas: float = 3.0  # sensor sigmas
    assoc_slope: float = 1.0  # pixels of slope (nearest-pixel lookup is off by up to ~0.7 px)
    free_space: str = "drop"  # drop | keep: points seen as free space by more neighbours than agree
    neighbors: int = 4  # k most-overlapping cameras each camera associates with (graph made symmetric)
    min_overlap: float = 0.02  # fraction of co-visible samples below which two cameras are not neighbours
    tile: int = 16  # pixels; association runs on tiles of this size that the overlap graph says are co-visible
    chunk_tiles: int = 1024  # tiles per association batch (bounds memory at any camera count; ~1 MB per channel stays in cache)
    voxel: float = 0.0  # optional output voxel size in metres (0 = none)
    format: str = "ply"  # ply | npz
    threads: int = 0  # torch CPU threads for fusion (0 = auto: the cores free now, by load average; `spark fuse` leaves one to decoding and writing)
    compile: str = "auto"  # on | off | auto (= on for `spark fuse` runs of >= 20 frames): torch.compile the kernels, ~2x on CPU after 15-35 s


@dataclass
class TemporalConfig:
    # Temporal stage in front of per-frame fusion (spark_cli/fusion/temporal.py, docs/fusion.md "Temporal stage"):
    # a per-camera, per-pixel running depth estimate with its variance in sigma_z(z) units (fuse.noise_*).
    stateless: bool = False  # True (`--stateless`): the paper's strictly per-frame fusion, no temporal stage
    k_sigma: float = 3.0  # a reading farther than k_sigma * sqrt(sigma_z^2 + estimate variance) resets its pixel
    k_motion: float = 3.5  # ... and a patch whose mean innovation exceeds k_motion / sqrt(its pixels) (slow motion)
    motion_block: int = 4  # pixels: that patch is a motion_block x motion_block block
    max_history: int = 8  # frames: the gain never drops below 1 / max_history (bounded history, keeps adapting)
    restart: int = 16  # frames: the two estimators restart in turn this often (exact chunk and --resume boundaries)
    reset_rot_deg: float = 0.5  # a camera whose pose changes by more than this between frames is reset
    reset_t: float = 0.01  # metres, the same for translation


@dataclass
class CalibConfig:
    prior: str = "auto"  # auto | features | geometric | file | rig
    ref: str = ""  # reference camera id (gauge); "" = first camera
    lambda_geo: float = 1.0  # weight of L_geo, Eq. 8 (unitless: every residual is divided by its noise sigma)
    mu_temp: float = 1.0  # weight of L_temp, Eq. 8 (1 = trust the accumulated past as much as its information says)
    frames: int = 2  # frames (spread over the range) whose matches are pooled for the static prior
    # features prior
    feature: str = "sift"  # sift | orb
    max_features: int = 2000  # keypoints per image
    ratio: float = 0.95  # loose ratio test (outliers are removed in 3D, see calib/rigidfit.py)
    ransac_threshold: float = 0.03  # metres, 3D inlier distance of lifted matches
    ransac_iterations: int = 2000  # hypotheses per camera pair
    ransac_seeds: int = 100  # hypotheses drawn from this many most rigidly-compatible matches (0 = all)
    min_inliers: int = 12  # pooled RANSAC inliers for a camera pair to count as overlapping
    # depth-only proposals (FPFH + batched RANSAC + ICP, calib/priors.py register_pair; ICP polish of every candidate)
    geo_voxel: float = 0.08  # metres, downsampling for FPFH and ICP (ICP ends at voxel/2, the dense term beyond; 5 cm: 4x slower)
    geo_ransac_iterations: int = 10000  # 3-point hypotheses per pair (one batch in torch; 2000 missed 60-deg pairs of plain rooms)
    geo_hypotheses: int = 4  # distinct ICP-refined solutions per pair handed to the verification (symmetric rooms)
    # cross-view checks against symmetric / wrong registrations
    photo_min_ncc: float = 0.2  # gray-value NCC of overlapping depth points a pose must reach (color registered; 0 = off)
    # verification of every placement (calib/verify.py; docs/calibration.md "Verification")
    verify_width: int = 160  # pixels: depth maps are scored on a grid about this wide (every pixel of it, not a sample)
    verify_sigmas: float = 5.0  # agreement tolerance in depth sigmas of both ends (3: right poses on real Kinect data, 7-Scenes, failed)
    verify_tol: float = 0.015  # metres: tolerance floor (candidates are ICP-polished to ~1 cm before scoring)
    verify_max_front: float = 0.06  # share of landed points allowed in front of a partner's surface (real Kinect: 3-5% at right poses)
    verify_min_agree: float = 0.3  # share of landed points that must agree with the partners' depth
    verify_min_normals: float = 0.3  # share of agreeing points whose normals agree (cos > 0.8)
    verify_min_points: int = 300  # landed points (both directions, all partners) needed to verify at all
    verify_front_weight: float = 3.0  # score = agree - weight * front
    verify_margin: float = 0.05  # the best candidate must beat the best distinct runner-up by this much of score
    verify_dyn_weight: float = 1.0  # score -= weight * share of moving points (people) in front of a partner's same-frame depth
    verify_max_dyn_front: float = 0.3  # a pose putting more of the moving points into seen-empty space fails (right poses: 0.4-20 %, turned look-alikes 76-99 %)
    verify_min_dyn_points: int = 100  # moving points landed on partners' depth needed for that evidence to count
    verify_people_ratio: float = 4.0  # a tie within the margin goes to the pose under which this many times more moving points coincide (verify._people_tie)
    verify_floor_deg: float = 3.0  # a pose must put the floor under the people within this of a partner's (floors: ~0.2 deg)
    verify_floor_dist: float = 0.05  # metres, ... and within this of its height
    verify_distinct_deg: float = 5.0  # candidates farther apart than this (or verify_distinct_t) are distinct
    verify_distinct_t: float = 0.1  # metres
    min_off_plane: float = 0.05  # below this share of its points off its 6 largest planes (4 cm), a depth-only / planes placement must pass the pin test
    place_max_partners: int = 3  # depth-only / planes / people proposals per camera and round: from this many placed partners (latest first)
    plane_max: int = 6  # planes per camera's background cloud for the plane proposals (calib/planes.py)
    plane_dist: float = 0.04  # metres: plane inlier distance (Kinect noise at 4 m)
    plane_min_share: float = 0.03  # of a camera's static points: smaller planes are not used
    plane_min_angle: float = 30.0  # degrees: a plane pair fixes a rotation only this far from parallel
    plane_angle_tol: float = 5.0  # degrees: matched plane pairs' angles, matched normals
    plane_hypotheses: int = 8  # distinct plane hypotheses per camera pair handed to the verification
    # moving people as texture-free correspondences (calib/people.py; docs/calibration.md "People as correspondences")
    people_frames: int = 6  # depth-only frames (spread over the range) whose moving foreground is tracked (0 = off)
    people_min_px: int = 30  # grid pixels (~160 px wide) a foreground blob needs to count as a person
    people_gate: float = 0.3  # metres: blob centroids of one person seen by two cameras (10-20 cm apart from two sides)
    people_min_spread: float = 0.3  # metres a hypothesis' two frames' centroids must be apart (else no rotation)
    people_min_frames: int = 3  # frames with a consistent blob correspondence a track hypothesis needs
    people_opposed_deg: float = 90.0  # a person seen by two cameras with rays this far apart is seen from opposite sides (pins nothing along them)
    slide_search: float = 1.0  # metres either way along a plane fit's free direction searched for where the people fit (0 = off)
    people_hypotheses: int = 2  # distinct track hypotheses per camera pair handed to the verification
    people_icp_iters: int = 15  # time-constrained ICP iterations
    people_icp_gate: float = 0.3  # metres: first ICP gate (shrinks by 0.7 per iteration to 2 static sigmas)
    people_icp_min_gate: float = 0.3  # metres: silhouette matches keep at least this gate
    people_icp_min_static_gate: float = 0.08  # metres: the static gate never shrinks below (3 Kinect sigmas at 4 m)
    people_icp_sigma: float = 0.05  # metres: foreground point-to-point sigma (Huber scale)
    people_icp_static_sigma: float = 0.01  # metres: static point-to-plane sigma
    pin_shift: float = 0.3  # metres: a depth-only / people placement is re-refined from this far around it along the camera's x, z
    pin_tol: float = 0.03  # metres: ... and must end within this of itself (else "not pinned down": plain walls slide)
    # prior uncertainty floors: L_net never trusts the prior more than this
    prior_sigma_rot_deg: float = 1.0  # degrees
    prior_sigma_t: float = 0.02  # metres
    # L_geo
    sigma_px: float = 3.0  # keypoint reprojection noise, pixels (wide-baseline SIFT localizes to a few px)
    sparse_weight: float = 1.0  # extra factor on the keypoint part of L_geo (0 = dense only)
    dense_samples: int = 1500  # source pixels per camera and frame for the dense term
    dense_planar_sigmas: float = 0.0  # dense term: only patches whose means lie on a plane within this x their noise (0 = off; 2 for mixed sensors: docs/calibration.md)
    dense_frames: int = 4  # frames whose depth enters the offline dense term (the colour frames, then depth-only people frames)
    dense_dist_start: float = 0.15  # metres, association gate of the first outer round (coarse priors)
    dense_dist_end: float = 0.02  # metres, gate of the last rounds (geometric schedule; 1 cm stopped start-dependent on real Kinect data)
    outer_iters: int = 5  # re-association rounds offline
    rig_outer_iters: int = 20  # rounds when starting from rig.yaml (several deg / cm off: the gate must shrink slowly)
    converge_rounds: int = 15  # extra rounds at the last gate until no camera moves more than converge_rot_deg / converge_t
    converge_rot_deg: float = 0.01  # degrees per round
    converge_t: float = 0.0005  # metres per round
    rig_dense_samples: int = 2000  # dense_samples when starting from rig.yaml
    depth_sigma0: float = 0.0012  # metres, depth noise at <= 0.4 m: sigma(z) = s0 + s2 (z - 0.4)^2
    depth_sigma2: float = 0.0019  # 1/metres, quadratic growth of depth noise
    robust_k: float = 2.0  # huber threshold in sigmas (dense: 2 x 1.2 mm near, more far)
    max_nfev: int = 20  # solver iterations per outer round
    solver: str = "lm"  # lm (normal-equation Levenberg-Marquardt, fast) | scipy (least_squares trf): same robust cost
    # failure checks: a camera is reported failed, never silently placed
    min_valid_depth: float = 0.05  # fraction of pixels with depth
    min_dense_inliers: int = 300  # associations (all partners, all frames) at the final pose
    max_sigma_rot_deg: float = 0.5  # degrees, geometric-only uncertainty above which a camera fails
    max_sigma_t: float = 0.02  # metres, same for translation
    # "uncertain" (placed, but flagged in the report): the accuracy the result claims and how it is checked
    accuracy_rot_deg: float = 0.1  # degrees, the claimed accuracy (docs/calibration.md)
    accuracy_t: float = 0.005  # metres
    accuracy_sigmas: float = 3.0  # uncertain when this many 1-sigma (largest axis) exceed the claim (right poses: errors 1-4 sigma)
    resolve_deg: float = 10.0  # degrees: an "ambiguous" tie this close is refined from both candidates (runner.resolve_ties)
    resolve_t: float = 0.3  # metres, same
    resolve_agree_deg: float = 0.05  # both refinements ending this close: one pose, placed
    resolve_agree_t: float = 0.002  # metres
    resolve_ncc_margin: float = 0.2  # a turned tie is settled by color when one pose's NCC leads every other by this
    max_norm_residual: float = 0.5  # uncertain above this median |residual| / noise sigma (good poses: 0.18-0.24)
    # online (Eq. 7)
    online_samples: int = 600  # source pixels per camera and frame
    online_downsample: int = 0  # per-frame depth taken every f-th pixel (0 = auto: about 160 px wide; 320x240 -> 2, VGA -> 4)
    online_iters: int = 1  # re-association rounds per frame (warm start: 2 measured no better)
    online_dist: float = 0.02  # metres, association gate per frame
    online_max_nfev: int = 1  # solver iterations per frame (0 = max_nfev; warm-started: 1 gave the same poses as 3 and 20); max_nfev on bump / settling frames
    online_prefetch: int = 3  # frames decoded ahead by background threads (0 = decode between steps: step timings not shared with decoding)
    temp_window: float = 30.0  # frames: information of the past decays with factor 1 - 1/window
    bump_inlier: float = 0.01  # metres, agreement distance of the consistency score
    bump_drop: float = 0.5  # a camera pair lost its agreement when it falls below this fraction of its baseline
    bump_share: float = 0.75  # a camera moved when the pairs that lost it carry this share of its usual agreement
    settle_rot_deg: float = 0.01  # degrees per frame: a re-initialized camera has settled below this change
    settle_t: float = 0.0005  # metres per frame, same for translation
    seed: int = 0  # RANSAC and pixel sampling
    device: str = "cpu"  # cpu | cuda | auto: where the per-pixel depth work runs (the solve is numpy; cuda untested here)


@dataclass
class EvalConfig:
    methods: str = "spark,spark-stateless,raw,raw-cut,open3d-naive,open3d-tsdf"  # spark: with the temporal stage; spark-stateless: without
    assoc_radius: float = 0.05  # metres: E_geom, camera i observes p if its depth along the ray to p is within this
    temp_radius: float = 0.02  # metres: E_temp correspondence (nearest neighbour at t+1); without gt also the motion threshold
    dynamic_margin: float = 0.03  # metres: with gt, output points this close to the dynamic mesh (t or t+1) are not static
    outlier_dist: float = 0.02  # metres: output point farther than this from the gt surface = outlier
    completeness_dist: float = 0.01  # metres: gt sample counts as covered if an output point is this close
    visible_tol: float = 0.02  # metres: gt sample visible if the camera ray first hits the mesh within this of it
    max_points: int = 20000  # output points sampled per frame and method for the metrics (fixed seed)
    gt_samples: int = 20000  # points sampled on the gt surface per frame for completeness
    baseline_voxel: float = 0.01  # metres: voxel size passed to the baselines
    depth_cut: float = 3.0  # metres: readings beyond are dropped by raw-cut, open3d-naive, open3d-tsdf (Open3D's default depth_trunc / depth_max); 0 = none
    depth_cuts: str = "2.5,3,3.5,4,5,none"  # metres: the cuts --sweep-depth-cut runs every baseline at (none = the whole sensor range)
    depth_cut_every: int = 1  # the depth-cut sweep runs on every k-th evaluated frame (SPARK is compared on the same frames)
    tsdf_min_views: int = 1  # open3d-tsdf extracts surfaces integrated from >= this many views (1: best F on the sample, docs/metrics.md)
    band_near: float = 2.0  # metres: range bands near < band_near <= mid < band_far <= far (depth in the nearest observing camera)
    band_far: float = 3.5  # metres
    seed: int = 0  # subsampling seed
    ablate_online: bool = True  # --ablate runs calibration online (per-frame estimates give stability)
    warmup: int = 1  # untimed calls of each method on the first frame before timing (allocation, kernels)
    sweep_frames: int = 10  # frames timed per camera count with --sweep-cams (the first ones of --frames)


@dataclass
class ImportConfig:
    # `spark import --cams K` frame choice (rig/importers/select.py docstring has the rule).
    min_overlap: float = 0.3  # share of a frame's depth points the other frame sees, to count as overlapping
    angle_weight: float = 0.5  # metres of pose distance per radian between viewing directions
    depth_tol: float = 0.05  # metres (or 5 % of depth if larger): depth agreement for a point to count as seen
    overlap_step: int = 8  # pixels: depth subsampling for the overlap test
    max_candidates: int = 300  # frames considered (every s-th frame of longer sequences)
    # multi-camera recordings (realsense | azure | kinoptic; rig/importers/multicam.py)
    sync_tolerance: float = 0.0  # seconds a frame may lie after a group's earliest one; 0 = half the frame period
    undistort_depth_jump: float = 0.03  # relative depth spread above which undistortion takes the nearest pixel
    occlusion_tol: float = 0.02  # metres behind the colour camera's z-buffer before a depth pixel counts as hidden
    color_format: str = "png"  # png | jpg for the written colour images
    jpeg_quality: int = 95  # 1-100, when color_format is jpg
    threads: int = 2  # cameras converted in parallel (undistortion, registration, PNG encoding)


@dataclass
class LiveConfig:
    # `spark run` (docs/live.md): the live loop, GMAC online + FUSE-Flow per frame as frames arrive.
    idle_timeout: float = 10.0  # seconds: --follow ends after this long without a new complete frame
    poll_interval: float = 0.005  # seconds between looks at a rig being written (a few stat calls per look)
    incomplete_timeout: float = 5.0  # seconds an image may stay incomplete (being written in place) before it is an error
    skip_after: float = 2.0  # seconds: a frame some camera never completes is skipped once later frames waited this long
    prefetch: int = 2  # frames read and decoded ahead on the source thread
    rerun_every: int = 1  # --rerun / --viewer: log every k-th frame's cloud (poses, events and metrics of every frame)
    quiet_fuse: bool = True  # writing and decoding ahead wait while fusion runs on several threads (a preempted thread stalls the region)
    overlap: str = "auto"  # on | off | auto (= on when a core is idle at the start): the stages before fusion (spark run: GMAC + filter; spark fuse: the temporal stage) run one frame ahead on their own thread


@dataclass
class SparkConfig:
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    calib: CalibConfig = field(default_factory=CalibConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    importer: ImportConfig = field(default_factory=ImportConfig)  # `spark import` ("import" is a Python keyword)
    live: LiveConfig = field(default_factory=LiveConfig)


def _coerce(value, typ, where: str, path):
    if typ is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if typ is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if typ is bool and isinstance(value, bool):
        return value
    if typ is str and isinstance(value, (str, int, float)) and not isinstance(value, bool):
        return str(value)
    args = typing.get_args(typ)
    if args and type(None) in args:  # Optional[X]: None or an X
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(value, inner[0], where, path)
    origin = typing.get_origin(typ)
    if origin in (list, tuple, dict) and isinstance(value, origin if origin is not tuple else (list, tuple)):
        return origin(value)
    raise SparkError(f"{where} must be {getattr(typ, '__name__', str(typ))}, got {value!r}", path)


def _apply(section, values: dict, prefix: str, path) -> None:
    hints = typing.get_type_hints(type(section))
    for key, value in values.items():
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(section))
            raise SparkError(f"unknown key '{prefix}{key}' (known: {known})", path)
        value = _coerce(value, hints[key], prefix + key, path)
        check_value(prefix + key, value, path)
        setattr(section, key, value)


def load_config(path: str | Path | None = None, overrides: dict | None = None, origins: dict | None = None) -> SparkConfig:
    """`origins` names where each override came from ({"fuse.voxel": "--voxel"}) for the error messages."""
    cfg = SparkConfig()
    if path is not None:
        path = Path(path)
        text = read_text(path, "config file")
        try:
            doc = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            raise SparkError("invalid YAML" + (f" at line {mark.line + 1}" if mark else ""), path) from None
        sections = [f.name for f in dataclasses.fields(cfg)]
        if not isinstance(doc, dict):
            raise SparkError(f"config must be a mapping of sections ({', '.join(sections)})", path)
        for name, values in doc.items():
            if name not in sections:
                raise SparkError(f"unknown section '{name}' (known: {', '.join(sections)})", path)
            if values is None:  # an empty section keeps its defaults
                continue
            if not isinstance(values, dict):
                raise SparkError(f"section '{name}' must be a mapping", path)
            _apply(getattr(cfg, name), values, f"{name}.", path)
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        section, _, key = dotted.partition(".")
        if not key or section not in [f.name for f in dataclasses.fields(cfg)]:
            raise SparkError(f"unknown setting '{dotted}'", "command line")
        _apply(getattr(cfg, section), {key: value}, f"{section}.", (origins or {}).get(dotted, "command line"))
    check_config(cfg, path)
    return cfg


def config_to_dict(cfg: SparkConfig) -> dict:
    return dataclasses.asdict(cfg)


def dump_default_yaml() -> str:
    header = "# SPARK default configuration (mirrors spark_cli/config.py; regenerate with `spark config`).\n"
    return header + yaml.safe_dump(config_to_dict(SparkConfig()), sort_keys=False)


# ---- value rules -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rule:
    """Allowed values of one knob. Numbers are finite and >= 0 unless `signed`; `positive`: > 0."""

    lo: float | None = None
    hi: float | None = None
    positive: bool = False
    signed: bool = False
    choices: tuple = ()


POS = Rule(positive=True)
UNIT = Rule(lo=0.0, hi=1.0)  # a fraction / probability
RULES: dict[str, Rule] = {
    "reader.threads": POS,
    "reader.summary_frames": POS,
    "synth.scene": Rule(choices=("structured", "complex", "dynamic", "random")),
    "synth.noise": Rule(choices=("none", "kinect", "realsense", "kinect-steps", "stereo", "multipath")),
    "synth.random_shape": Rule(choices=("any", "box", "L", "open")),
    "synth.random_texture": Rule(choices=("any", "plain", "mixed", "textured")),
    "synth.random_layout": Rule(choices=("any", "ring", "arc", "facing", "corners")),
    "synth.random_people": Rule(choices=("any", "none", "walking")), "synth.random_symmetric": Rule(choices=("any", "yes", "no")),
    "synth.random_cams": Rule(hi=64),
    "synth.cams": POS, "synth.frames": POS, "synth.width": POS, "synth.height": POS, "synth.fps": POS,
    "synth.depth_scale": POS, "synth.threads": POS, "synth.flying": UNIT,
    "synth.color_format": Rule(choices=("png", "jpg")),
    "synth.jpeg_quality": Rule(lo=1, hi=100), "synth.png_compression": Rule(lo=0, hi=9),
    "fuse.device": Rule(choices=("auto", "cpu", "cuda")),
    "live.overlap": Rule(choices=("auto", "on", "off")),
    "fuse.tau": UNIT, "fuse.sigma_unit": POS, "fuse.min_overlap": UNIT, "fuse.tile": Rule(lo=2), "fuse.chunk_tiles": POS,
    "fuse.free_space": Rule(choices=("drop", "keep")), "fuse.format": Rule(choices=("ply", "npz")),
    "fuse.compile": Rule(choices=("on", "off", "auto")),
    "temporal.k_sigma": POS, "temporal.k_motion": POS, "temporal.motion_block": Rule(lo=1), "temporal.max_history": Rule(lo=1), "temporal.restart": Rule(lo=1), "temporal.reset_rot_deg": POS, "temporal.reset_t": POS,
    "calib.prior": Rule(choices=("auto", "features", "geometric", "file", "rig")),
    "calib.feature": Rule(choices=("sift", "orb")), "calib.solver": Rule(choices=("lm", "scipy")),
    "calib.device": Rule(choices=("cpu", "cuda", "auto")),
    "calib.frames": POS, "calib.max_features": POS, "calib.ratio": Rule(positive=True, hi=1.0), "calib.ransac_threshold": POS,
    "calib.ransac_iterations": POS, "calib.min_inliers": Rule(lo=3), "calib.geo_voxel": POS,
    "calib.geo_ransac_iterations": POS, "calib.geo_hypotheses": POS,
    "calib.photo_min_ncc": Rule(lo=-1.0, hi=1.0, signed=True),
    "calib.prior_sigma_rot_deg": POS, "calib.prior_sigma_t": POS, "calib.sigma_px": POS, "calib.dense_samples": POS, "calib.dense_planar_sigmas": Rule(lo=0.0),
    "calib.dense_frames": POS, "calib.dense_dist_start": POS, "calib.dense_dist_end": POS, "calib.outer_iters": POS,
    "calib.rig_outer_iters": POS, "calib.rig_dense_samples": POS, "calib.depth_sigma0": POS, "calib.robust_k": POS,
    "calib.max_nfev": POS, "calib.min_valid_depth": UNIT, "calib.max_sigma_rot_deg": POS, "calib.max_sigma_t": POS, "calib.accuracy_rot_deg": POS, "calib.accuracy_t": POS, "calib.accuracy_sigmas": POS, "calib.max_norm_residual": POS, "calib.resolve_deg": POS, "calib.resolve_t": POS, "calib.resolve_agree_deg": POS, "calib.resolve_agree_t": POS, "calib.resolve_ncc_margin": POS,
    "calib.online_samples": POS, "calib.online_iters": POS, "calib.online_dist": POS, "calib.temp_window": POS,
    "calib.verify_width": POS, "calib.verify_sigmas": POS, "calib.verify_tol": POS, "calib.verify_max_front": UNIT,
    "calib.verify_min_agree": UNIT, "calib.verify_min_normals": UNIT, "calib.verify_min_points": POS, "calib.verify_front_weight": Rule(lo=0.0),
    "calib.verify_margin": UNIT, "calib.verify_dyn_weight": Rule(lo=0.0), "calib.verify_max_dyn_front": UNIT, "calib.verify_min_dyn_points": POS, "calib.verify_people_ratio": Rule(lo=1.0), "calib.verify_floor_deg": POS, "calib.verify_floor_dist": POS, "calib.verify_distinct_deg": POS, "calib.verify_distinct_t": POS, "calib.min_off_plane": UNIT,
    "calib.place_max_partners": POS, "calib.plane_max": POS, "calib.plane_dist": POS, "calib.plane_min_share": UNIT, "calib.plane_min_angle": Rule(lo=1.0, hi=89.0), "calib.plane_angle_tol": POS, "calib.plane_hypotheses": POS,
    "calib.people_frames": Rule(lo=0), "calib.people_min_px": POS, "calib.people_gate": POS, "calib.people_min_spread": POS,
    "calib.people_min_frames": POS, "calib.people_opposed_deg": Rule(lo=0.0, hi=180.0), "calib.slide_search": Rule(lo=0.0), "calib.people_hypotheses": POS, "calib.people_icp_iters": POS, "calib.people_icp_gate": POS,
    "calib.people_icp_min_gate": POS, "calib.people_icp_min_static_gate": POS, "calib.people_icp_sigma": POS, "calib.people_icp_static_sigma": POS, "calib.pin_shift": POS, "calib.pin_tol": POS,
    "calib.bump_inlier": POS, "calib.bump_drop": UNIT, "calib.bump_share": UNIT,
    "eval.assoc_radius": POS, "eval.temp_radius": POS, "eval.outlier_dist": POS, "eval.completeness_dist": POS,
    "eval.visible_tol": POS, "eval.gt_samples": POS, "eval.baseline_voxel": POS, "eval.sweep_frames": POS,
    "importer.min_overlap": UNIT, "importer.depth_tol": POS, "importer.overlap_step": POS, "importer.max_candidates": POS,
}


def check_value(dotted: str, value, where) -> None:
    """Raise a one-line SparkError (naming `where`: the config file or the option) if `value` breaks the knob's rule."""
    rule = RULES.get(dotted, Rule())
    if isinstance(value, str):
        if rule.choices and value not in rule.choices:
            raise SparkError(f"{dotted} must be one of {', '.join(rule.choices)}, got {value!r}", where)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        number(value, dotted, where, positive=rule.positive, signed=rule.signed, lo=rule.lo, hi=rule.hi)


def check_config(cfg: SparkConfig, where=None) -> None:
    """Rules between knobs (each knob alone is checked as it is set)."""
    if cfg.fuse.alpha + cfg.fuse.gamma <= 0:
        raise SparkError("fuse.alpha + fuse.gamma must be positive (the confidence C is divided by it)", where or "config")
    if cfg.fuse.tile & (cfg.fuse.tile - 1):
        raise SparkError(f"fuse.tile must be a power of two (tiles index by bit shifts), got {cfg.fuse.tile}", where or "config")
