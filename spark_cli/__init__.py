"""SPARK: real-time multi-camera RGB-D calibration and fusion.

Conventions everywhere: metres; poses are camera-to-world 4x4 (T_world_cam); OpenCV camera axes
(x right, y down, z forward); depth PNGs are uint16 in depth_scale units (1000 = mm), 0 = no measurement.
"""

__version__ = "0.1.0"
