"""Every knob of SPARK in one typed config with defaults; configs/default.yaml mirrors it.

`load_config(path, overrides)` reads YAML (unknown keys and wrong types are errors naming the file),
then applies command-line overrides given as {"section.key": value}.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from spark_cli.errors import SparkError


@dataclass
class ReaderConfig:
    prefetch: int = 3  # frames decoded ahead of compute
    threads: int = 4  # image decoding threads


@dataclass
class SynthConfig:
    scene: str = "structured"  # structured | complex | dynamic
    cams: int = 8
    frames: int = 10
    width: int = 640
    height: int = 480
    fps: float = 30.0
    noise: str = "kinect"  # none | kinect | realsense
    seed: int = 0
    perturb: str = ""  # "5deg,10cm": rig.yaml extrinsics disturbed by that much
    bump: str = ""  # "3@40:2deg,5cm": camera 3 moves at frame 40
    depth_scale: float = 1000.0


@dataclass
class FuseConfig:
    device: str = "auto"  # auto | cpu | cuda
    # Measurement confidence, Eq. 10 (see docs/fusion.md for units and normalization).
    alpha: float = 0.5
    beta: float = 0.5
    gamma: float = 1.0
    delta: float = 1.0
    tau: float = 0.6  # confidence gate, Eq. 14
    neighbors: int = 4  # k most-overlapping cameras each camera associates with
    voxel: float = 0.0  # optional output voxel size in metres (0 = none)
    format: str = "ply"  # ply | npz


@dataclass
class CalibConfig:
    prior: str = "auto"  # auto | features | geometric | file | rig
    ref: str = ""  # reference camera id (gauge); "" = first camera
    lambda_geo: float = 1.0  # weight of L_geo, Eq. 8
    mu_temp: float = 1.0  # weight of L_temp, Eq. 8
    frames: int = 5  # frames accumulated for the static prior


@dataclass
class EvalConfig:
    methods: str = "spark,raw,open3d-naive,open3d-tsdf"
    assoc_radius: float = 0.01  # metres
    outlier_dist: float = 0.02  # metres
    completeness_dist: float = 0.01  # metres


@dataclass
class SparkConfig:
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    calib: CalibConfig = field(default_factory=CalibConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def _coerce(value, typ, where: str, path):
    if typ is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if typ is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if typ is bool and isinstance(value, bool):
        return value
    if typ is str and isinstance(value, (str, int, float)) and not isinstance(value, bool):
        return str(value)
    raise SparkError(f"{where} must be {typ.__name__}, got {value!r}", path)


def _apply(section, values: dict, prefix: str, path) -> None:
    hints = typing.get_type_hints(type(section))
    for key, value in values.items():
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(section))
            raise SparkError(f"unknown key '{prefix}{key}' (known: {known})", path)
        setattr(section, key, _coerce(value, hints[key], prefix + key, path))


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> SparkConfig:
    cfg = SparkConfig()
    if path is not None:
        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except FileNotFoundError:
            raise SparkError("config file not found", path) from None
        except yaml.YAMLError:
            raise SparkError("invalid YAML", path) from None
        if not isinstance(doc, dict):
            raise SparkError("config must be a mapping of sections (reader, synth, fuse, calib, eval)", path)
        for name, values in doc.items():
            if not hasattr(cfg, name):
                raise SparkError(f"unknown section '{name}' (known: {', '.join(f.name for f in dataclasses.fields(cfg))})", path)
            if not isinstance(values, dict):
                raise SparkError(f"section '{name}' must be a mapping", path)
            _apply(getattr(cfg, name), values, f"{name}.", path)
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        section, key = dotted.split(".", 1)
        _apply(getattr(cfg, section), {key: value}, f"{section}.", "command line")
    return cfg


def config_to_dict(cfg: SparkConfig) -> dict:
    return dataclasses.asdict(cfg)


def dump_default_yaml() -> str:
    header = "# SPARK default configuration (mirrors spark_cli/config.py; regenerate with `spark config`).\n"
    return header + yaml.safe_dump(config_to_dict(SparkConfig()), sort_keys=False)
