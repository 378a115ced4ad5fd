"""JIT warm-up: compile (or load from numba's on-disk cache) every kernel once, at start-up, never in a cycle."""

from __future__ import annotations

import numpy as np

from kinematics.fk import forward_kinematics, forward_kinematics_batch
from kinematics.geometry import Geometry
from kinematics.ik import readings_for_pose, readings_from_poses
from kinematics.jacobian import error_jacobian


def warm_up(geometry: Geometry) -> None:
    """Run FK, batch FK and the error Jacobian once on `geometry` so later calls are compiled."""
    home = np.asarray(geometry.home)
    readings = readings_from_poses(geometry, home)[0]
    forward_kinematics(geometry, readings, home)
    readings_for_pose(geometry, home)
    forward_kinematics_batch(geometry, readings[None], home)  # the serial kernel; the parallel one compiles on first use
    error_jacobian(geometry, home[None], readings[None])
