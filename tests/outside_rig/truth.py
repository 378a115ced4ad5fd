"""The outside rig's hidden truth: a perturbed geometry and where the base sits in the CMM frame, from a seed."""

from __future__ import annotations

import dataclasses

import numpy as np

from kinematics import Geometry

JOINT_SIGMA_MM = 0.7  # each joint coordinate, base and platform
OFFSET_SIGMA_MM = 0.7
SCALE_SIGMA = 1e-4
# the base frame in the CMM frame (mm, rad): a CMM whose table corner is its origin, turned by 20 degrees
CMM_FRAME = (2500.0, 2450.0, 200.0, np.radians(0.15), np.radians(-0.25), np.radians(20.0))
# the "tape measure" a user would give with --cmm-frame: a few mm and tenths of a degree off
GUESS_ERROR = (1.5, -2.0, 1.0, np.radians(0.02), np.radians(-0.03), np.radians(0.05))  # ~3 mm at the balls


def hidden_truth(nominal: Geometry, seed: int) -> Geometry:
    """The rig's true geometry: `nominal` with its joints, offsets and scales perturbed (mm, dimensionless)."""
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        nominal, name=f"outside rig truth (seed {seed})",
        base=nominal.base + rng.normal(0.0, JOINT_SIGMA_MM, (6, 3)),
        platform=nominal.platform + rng.normal(0.0, JOINT_SIGMA_MM, (6, 3)),
        offset=nominal.offset + rng.normal(0.0, OFFSET_SIGMA_MM, 6),
        scale=nominal.scale + rng.normal(0.0, SCALE_SIGMA, 6), covariance=None)


def cmm_frame_guess() -> tuple[float, ...]:
    """The rough base frame in the CMM frame for --cmm-frame: x, y, z mm and roll, pitch, yaw degrees."""
    pose = np.add(CMM_FRAME, GUESS_ERROR)
    return (*[float(v) for v in pose[:3]], *[float(np.degrees(v)) for v in pose[3:]])
