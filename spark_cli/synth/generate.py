"""`generate`: write a complete synthetic rig directory (rig.yaml, color, depth, gt/) for a SynthConfig.

Rendering is cached per camera: the static scene is cast only when a camera's pose changes (first frame, bumps);
each frame then casts the (small) dynamic mesh, composites, adds fresh sensor noise, and hands the PNG/JPEG
encoding to a thread pool so it overlaps the next frame's rendering. Same seed -> byte-identical files.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import re
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from spark_cli.config import SynthConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.io.atomic import atomic_dir
from spark_cli.rig.format import CameraSpec, RigSpec, frame_name, save_rig
from spark_cli.rig.groundtruth import POSES, save_poses
from spark_cli.synth.layout import kinect_intrinsics, ring_layout
from spark_cli.synth.noise import MODELS, apply_noise, to_uint16
from spark_cli.synth.render import Hits, MeshRaycaster, composite, make_rays, rays_at
from spark_cli.synth import random_scene
from spark_cli.synth.scenes import CENTER, SCENES, build_scene

ALL_SCENES = SCENES + ("random",)

CHUNK = 8  # cameras rendered and noised together (one ray-cast call each); bounds memory for big rigs
_ANGLE = {"deg": 1.0, "rad": 180.0 / np.pi}
_LENGTH = {"m": 1.0, "cm": 0.01, "mm": 0.001}


@dataclass(frozen=True)
class Bump:
    cam: int  # camera index
    frame: int  # first frame with the new pose
    rot_deg: float
    trans_m: float


def parse_motion(spec: str, what: str) -> tuple[float, float]:
    """'5deg,10cm' -> (5.0 degrees, 0.10 metres). Units: deg|rad and m|cm|mm, in either order."""
    parts = [p.strip() for p in str(spec).split(",")]
    rot = trans = None
    for p in parts:
        m = re.fullmatch(r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(deg|rad|m|cm|mm)", p)
        if not m:
            rot = trans = None
            break
        value, unit = float(m.group(1)), m.group(2)
        if unit in _ANGLE and rot is None:
            rot = value * _ANGLE[unit]
        elif unit in _LENGTH and trans is None:
            trans = value * _LENGTH[unit]
        else:
            rot = trans = None
            break
    if len(parts) != 2 or rot is None or trans is None:
        raise SparkError(f"bad value {spec!r}: expected ANGLE,DISTANCE like 5deg,10cm (units deg|rad and m|cm|mm)", what)
    return rot, trans


def parse_bumps(spec: str, cams: int, frames: int) -> list[Bump]:
    """'3@40:2deg,5cm;1@10:1deg,2cm' -> Bumps (camera index @ frame : motion), sorted by frame."""
    out = []
    for item in [s.strip() for s in str(spec).split(";") if s.strip()]:
        m = re.fullmatch(r"(\d+)@(\d+):(.+)", item)
        if not m:
            raise SparkError(f"bad value {item!r}: expected CAM@FRAME:ANGLE,DISTANCE like 3@40:2deg,5cm", "--bump")
        cam, frame = int(m.group(1)), int(m.group(2))
        if cam >= cams:
            raise SparkError(f"bad value {item!r}: camera {cam} does not exist (--cams {cams}: 0..{cams - 1})", "--bump")
        if not 1 <= frame < frames:
            raise SparkError(f"bad value {item!r}: frame must be in 1..{frames - 1} (--frames {frames})", "--bump")
        rot, trans = parse_motion(m.group(3), "--bump")
        out.append(Bump(cam, frame, rot, trans))
    return sorted(out, key=lambda b: (b.frame, b.cam))


def check_config(cfg: SynthConfig) -> None:
    """Every user-facing value is checked before anything is rendered (one-line SparkErrors)."""
    if cfg.scene not in ALL_SCENES:
        raise SparkError(f"unknown scene {cfg.scene!r} (choose {', '.join(ALL_SCENES)})", "--scene")
    if cfg.scene == "random":
        random_scene.check(cfg)
    if cfg.perturb and not cfg.rig_poses:
        raise SparkError("--perturb disturbs the rig.yaml extrinsics, which synth.rig_poses false leaves out", "--perturb")
    if cfg.noise not in MODELS:
        raise SparkError(f"unknown noise model {cfg.noise!r} (choose {', '.join(MODELS)})", "--noise")
    for name, lo in (("cams", 1), ("frames", 1), ("width", 16), ("height", 16), ("threads", 1)):
        if getattr(cfg, name) < lo:
            raise SparkError(f"must be at least {lo}, got {getattr(cfg, name)}", f"--{name}")
    if not cfg.fps > 0:
        raise SparkError(f"must be positive, got {cfg.fps}", "--fps")
    if not cfg.depth_scale > 0:
        raise SparkError(f"must be positive, got {cfg.depth_scale}", "synth.depth_scale")
    if cfg.color_format not in ("png", "jpg", "npy"):
        raise SparkError(f"must be png, jpg or npy, got {cfg.color_format!r}", "synth.color_format")
    if cfg.depth_format not in ("png", "npy"):
        raise SparkError(f"must be png or npy, got {cfg.depth_format!r}", "synth.depth_format")
    if not 0 <= cfg.flying <= 1:
        raise SparkError(f"must be in [0, 1], got {cfg.flying}", "synth.flying")
    if not 0 <= cfg.png_compression <= 9 or not 1 <= cfg.jpeg_quality <= 100:
        raise SparkError("png_compression must be 0..9 and jpeg_quality 1..100", "synth")


@dataclass
class Scene:
    """What generate renders: the static mesh, the moving one at time t (None: nothing moves), the frame-0
    camera poses (N,4,4) and, for the random scene, what was drawn (gt/scene.json)."""

    static: object
    dynamic: object
    poses: np.ndarray
    params: dict | None = None


def make_scene(cfg: SynthConfig) -> Scene:
    if cfg.scene == "random":
        rs = random_scene.build(cfg)
        return Scene(rs.static, rs.dynamic if rs.walkers else None, rs.poses, rs.params)
    dynamic = (lambda t: build_scene(cfg.scene, cfg.seed, t)[1]) if cfg.scene == "dynamic" else None
    return Scene(build_scene(cfg.scene, cfg.seed, 0.0)[0], dynamic, ring_layout(cfg.cams, cfg.seed, CENTER))


def gt_poses(cfg: SynthConfig, bumps: list[Bump], base: np.ndarray) -> np.ndarray:
    """(T,N,4,4) exact per-frame T_world_cam: the layout `base`, with each bump applied from its frame on."""
    poses = np.repeat(base[None], cfg.frames, axis=0)
    rng = np.random.default_rng([cfg.seed, 21])
    for b in bumps:
        poses[b.frame :, b.cam] = se3.perturb(poses[b.frame, b.cam], b.rot_deg, b.trans_m, rng)
    return poses


def rig_poses(cfg: SynthConfig, first: np.ndarray) -> np.ndarray:
    """The poses rig.yaml advertises: the frame-0 gt poses, each disturbed by exactly --perturb if given."""
    if not cfg.perturb:
        return first.copy()
    rot, trans = parse_motion(cfg.perturb, "--perturb")
    rng = np.random.default_rng([cfg.seed, 20])
    return np.stack([se3.perturb(T, rot, trans, rng) for T in first])


def _fix_zip_times(path: Path) -> None:
    """np.savez stamps the current time into the zip; rewrite with a fixed one so reruns are byte-identical."""
    with zipfile.ZipFile(path) as z:
        items = [(i, z.read(i.filename)) for i in z.infolist()]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for info, data in items:
            zi = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zi.external_attr = 0o644 << 16
            z.writestr(zi, data)


class _Writer:
    """Encodes and writes images on a thread pool, with at most `depth` frames in flight (flat memory)."""

    def __init__(self, threads: int, depth: int = 3):
        self.pool = cf.ThreadPoolExecutor(max_workers=threads)
        self.frames: deque = deque()
        self.depth = depth

    def frame(self, jobs: list) -> None:
        self.frames.append([self.pool.submit(*j) for j in jobs])
        while len(self.frames) > self.depth:
            for f in self.frames.popleft():
                f.result()

    def close(self) -> None:
        try:
            while self.frames:
                for f in self.frames.popleft():
                    f.result()
        finally:
            self.pool.shutdown(wait=True)


def _write_bytes(path: Path, data: bytes) -> None:
    path.write_bytes(data)


def _encode(path: Path, img: np.ndarray, params: list) -> bytes:
    """The file's bytes; .npy is the raw container (rig/container.py), colour given in OpenCV's BGR stored as RGB."""
    if path.suffix == ".npy":
        import io

        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(img[..., ::-1] if img.ndim == 3 else img), allow_pickle=False)
        return buf.getvalue()
    ok, buf = cv2.imencode(path.suffix, img, params)
    if not ok:
        raise SparkError("image encoding failed", path)
    return buf.tobytes()


def _encode_write(path: Path, img: np.ndarray, params: list) -> None:
    path.write_bytes(_encode(path, img, params))


def _boxes(mesh) -> list[np.ndarray]:
    """(8,3) bounding-box corners of each dynamic part (one per object id: torso, head, legs, arms, ...)."""
    out = []
    for g in np.unique(mesh.obj):
        v = mesh.vertices[np.unique(mesh.triangles[mesh.obj == g])]
        lo, hi = v.min(0), v.max(0)
        out.append(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]))
    return out


def _cast_dynamic(caster: MeshRaycaster, mesh, poses: np.ndarray, K: np.ndarray, H: int, W: int, static_depth: torch.Tensor) -> Hits:
    """Render the dynamic mesh for cameras `poses` (B,4,4), casting only the rays inside the union of each
    camera's image rectangles of the dynamic parts' bounding boxes (the other rays miss it). Only hits in
    front of `static_depth` are shaded."""
    B = len(poses)
    sel = np.zeros((B, H, W), dtype=bool)
    if mesh.n_faces:
        for corners in _boxes(mesh):
            for i in range(B):
                pc = se3.apply(se3.inverse(poses[i]), corners)
                if (pc[:, 2] <= 1e-3).any():  # the box reaches behind the camera: cast the whole image
                    sel[i] = True
                    continue
                u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
                v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
                u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, W)
                v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, H)
                if u0 < u1 and v0 < v1:
                    sel[i, v0:v1, u0:u1] = True
    z = torch.zeros((B, H, W))
    full = Hits(z, torch.zeros((B, H, W, 3), dtype=torch.uint8), z.clone(), torch.zeros((B, H, W), dtype=torch.bool))
    b, v, u = (torch.from_numpy(a) for a in np.nonzero(sel))
    if len(b):
        h = caster.cast(rays_at(poses, K, b, v, u), in_front_of=static_depth[b, v, u])
        full.depth[b, v, u], full.color[b, v, u], full.cos[b, v, u], full.hit[b, v, u] = h.depth, h.color, h.cos, h.hit
    return full


def generate(out: Path, cfg: SynthConfig, progress: bool = True, overwrite: bool = False) -> Path:
    """Render cfg.frames synchronized frames of cfg.cams cameras into the rig directory `out`; returns `out`.

    Torch runs single-threaded meanwhile: the per-pixel ops are short, and on a shared 2-core machine extra
    torch threads mostly wait for each other; the cores go to open3d's ray casting and the encoding threads.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _generate(Path(out), cfg, progress, overwrite)
    finally:
        torch.set_num_threads(before)


def _generate(out: Path, cfg: SynthConfig, progress: bool, overwrite: bool) -> Path:
    check_config(cfg)
    scene = make_scene(cfg)
    cfg = dataclasses.replace(cfg, cams=len(scene.poses))  # the random scene draws its camera count
    bumps = parse_bumps(cfg.bump, cfg.cams, cfg.frames) if cfg.bump else []
    poses = gt_poses(cfg, bumps, scene.poses)
    advertised = rig_poses(cfg, poses[0]) if cfg.rig_poses else [None] * cfg.cams
    intr = kinect_intrinsics(cfg.width, cfg.height)
    K = intr.K
    ids = [f"cam{i:02d}" for i in range(cfg.cams)]
    H, W = cfg.height, cfg.width
    ext = "." + cfg.color_format
    cparams = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, cfg.png_compression]
    pparams = [cv2.IMWRITE_PNG_COMPRESSION, cfg.png_compression]
    dynamic_scene = scene.dynamic is not None

    with atomic_dir(out, overwrite=overwrite) as tmp:
        cams = [CameraSpec(cid, W, H, intr, advertised[i]) for i, cid in enumerate(ids)]
        save_rig(RigSpec(f"synth-{cfg.scene}-seed{cfg.seed}", cfg.fps, cams, cfg.depth_scale, tmp), tmp)
        gt = tmp / "gt"
        save_poses(gt, poses, ids)
        _fix_zip_times(gt / POSES)
        static_mesh = scene.static
        static_mesh.save_ply(gt / "scene.ply")
        if scene.params is not None:
            (gt / "scene.json").write_text(json.dumps(scene.params, indent=1))
        for cid in ids:
            for sub in (tmp / cid / "color", tmp / cid / "depth", gt / "masks" / cid):
                sub.mkdir(parents=True, exist_ok=True)
        if dynamic_scene:
            (gt / "dynamic").mkdir()

        static = MeshRaycaster(static_mesh, cfg.seed, intr.fx)
        cache_pose = np.full((cfg.cams, 4, 4), np.nan)
        shape = (cfg.cams, H, W)
        cache = Hits(torch.zeros(shape), torch.zeros(shape + (3,), dtype=torch.uint8), torch.zeros(shape), torch.zeros(shape, dtype=torch.bool))
        color_bytes: dict[int, bytes] = {}  # encoded static-only color per camera (valid while its pose holds)
        _, zero_mask = cv2.imencode(".png", np.zeros((H, W), np.uint8), pparams)
        zero_mask = zero_mask.tobytes()
        writer = _Writer(cfg.threads)
        try:
            for t in tqdm(range(cfg.frames), desc="spark synth", unit="frame", disable=not progress):
                Pt = poses[t]
                changed = [i for i in range(cfg.cams) if not np.array_equal(Pt[i], cache_pose[i])]
                for c0 in range(0, len(changed), CHUNK):  # static render: once per camera pose
                    sel = changed[c0 : c0 + CHUNK]
                    h = static.cast(make_rays(Pt[sel], K, H, W))
                    cache.depth[sel], cache.color[sel], cache.cos[sel], cache.hit[sel] = h.depth, h.color, h.cos, h.hit
                    cache_pose[sel] = Pt[sel]
                    for i in sel:
                        color_bytes.pop(i, None)
                if dynamic_scene:
                    dyn_mesh = scene.dynamic(t / cfg.fps)
                    dyn_caster = MeshRaycaster(dyn_mesh, cfg.seed, intr.fx)
                gen = torch.Generator().manual_seed(int(np.random.SeedSequence([cfg.seed, 30, t]).generate_state(1, np.uint64)[0] >> 1))
                name = frame_name(t)
                jobs = []
                for c0 in range(0, cfg.cams, CHUNK):  # chunks of cameras: memory stays flat for big rigs
                    sel = slice(c0, min(c0 + CHUNK, cfg.cams))
                    part = Hits(cache.depth[sel], cache.color[sel], cache.cos[sel], cache.hit[sel])
                    if dynamic_scene:
                        part, mask = composite(part, _cast_dynamic(dyn_caster, dyn_mesh, Pt[sel], K, H, W, part.depth))
                    else:
                        mask = torch.zeros(part.depth.shape, dtype=torch.bool)
                    noisy = apply_noise(part.depth, cfg.noise, gen, part.cos, K, flying=cfg.flying)
                    depth16 = to_uint16(noisy, cfg.depth_scale)
                    masks, colors = mask.numpy(), part.color.numpy()
                    for j, i in enumerate(range(sel.start, sel.stop)):
                        cid = ids[i]
                        cpath = tmp / cid / "color" / (name + ext)
                        if masks[j].any():
                            jobs.append((_encode_write, cpath, cv2.cvtColor(colors[j], cv2.COLOR_RGB2BGR), cparams))
                            jobs.append((_encode_write, gt / "masks" / cid / f"{name}.png", masks[j].astype(np.uint8) * 255, pparams))
                        else:  # the static render: encode once, reuse the bytes
                            if i not in color_bytes:
                                color_bytes[i] = _encode(cpath, cv2.cvtColor(colors[j], cv2.COLOR_RGB2BGR), cparams)
                            jobs.append((_write_bytes, cpath, color_bytes[i]))
                            jobs.append((_write_bytes, gt / "masks" / cid / f"{name}.png", zero_mask))
                        jobs.append((_encode_write, tmp / cid / "depth" / f"{name}.{cfg.depth_format}", depth16[j], pparams))
                if dynamic_scene:
                    jobs.append((dyn_mesh.save_ply, gt / "dynamic" / f"{name}.ply"))
                writer.frame(jobs)
        finally:
            writer.close()
    return out
