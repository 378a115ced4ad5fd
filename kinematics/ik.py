"""Inverse kinematics (paper eqs. 1–3), vectorised over N poses."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import _kernels as k
from kinematics.geometry import Geometry
from kinematics.pose import Poses, rotation_matrices


class IKResult(NamedTuple):
    """Leg vectors (N, 6, 3) mm, lengths (N, 6) mm, sensor readings (N, 6) mm, within_stroke (N, 6) bool."""

    leg_vectors: NDArray[np.float64]
    lengths: NDArray[np.float64]
    readings: NDArray[np.float64]
    within_stroke: NDArray[np.bool_]


def inverse_kinematics(geometry: Geometry, poses: ArrayLike) -> IKResult:
    """Leg vectors l_i = R·a_i + p − b_i, lengths, readings and stroke check for (N, 6) or (6,) poses (mm, rad)."""
    p: Poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    rotations = rotation_matrices(p[:, 3:])
    vectors = np.einsum("nij,lj->nli", rotations, geometry.platform) + p[:, None, :3] - geometry.base[None]
    lengths = np.sqrt(np.einsum("nli,nli->nl", vectors, vectors))
    readings = (lengths - geometry.offset) / (1.0 + geometry.scale)
    within = (readings >= geometry.stroke[:, 0]) & (readings <= geometry.stroke[:, 1])
    return IKResult(vectors, lengths, readings, within)


def readings_from_poses(geometry: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """Sensor readings (N, 6) in mm for (N, 6) poses in mm and rad; no stroke check."""
    return inverse_kinematics(geometry, poses).readings


def lengths_from_readings(geometry: Geometry, readings: ArrayLike) -> NDArray[np.float64]:
    """Leg lengths in mm from sensor readings in mm: offset + (1 + scale)·reading."""
    return geometry.offset + (1.0 + geometry.scale) * np.asarray(readings, dtype=np.float64)


def readings_for_pose(geometry: Geometry, pose: ArrayLike) -> tuple[NDArray[np.float64], bool]:
    """Readings (6,) mm of one pose (mm, rad) and whether all lie within the stroke; compiled, for the loop."""
    out = np.empty(6)
    inside = k.ik_one(geometry.base, geometry.platform, geometry.offset, geometry.scale, geometry.stroke,
                      np.asarray(pose, dtype=np.float64), out)
    return out, bool(inside)
