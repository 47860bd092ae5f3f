"""Synthetic multi-camera RGB-D rigs with exact ground truth (`spark synth`, docs/synthetic.md)."""

from spark_cli.synth.generate import generate, parse_bumps, parse_motion
from spark_cli.synth.noise import apply_noise, kinect_sigma_z, realsense_sigma_z
from spark_cli.synth.scenes import build_scene

__all__ = ["generate", "build_scene", "apply_noise", "kinect_sigma_z", "realsense_sigma_z", "parse_motion", "parse_bumps"]
