"""Pose conventions: [x, y, z, roll, pitch, yaw], platform frame in base frame, R = Rz(yaw)·Ry(pitch)·Rx(roll).

Code works in mm and rad; files, CSV and CLI output in mm and degrees (`pose_to_display`, `pose_from_display`).
Quaternions ([x, y, z, w], Hamilton) appear only at the edges: logs and Foxglove.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vector3 = NDArray[np.float64]  # (3,)
Points = NDArray[np.float64]  # (M, 3)
Pose = NDArray[np.float64]  # (6,) mm, rad
Poses = NDArray[np.float64]  # (N, 6) mm, rad
Rotation = NDArray[np.float64]  # (3, 3)
Rotations = NDArray[np.float64]  # (N, 3, 3)
Quaternion = NDArray[np.float64]  # (4,) x, y, z, w
Readings = NDArray[np.float64]  # (6,) or (N, 6) sensor readings, mm


def rotation_matrices(rpy: ArrayLike) -> Rotations:
    """Rotation matrices Rz(yaw)·Ry(pitch)·Rx(roll) for (N, 3) angles in rad."""
    angles = np.asarray(rpy, dtype=np.float64).reshape(-1, 3)
    cr, cp, cy = np.cos(angles).T
    sr, sp, sy = np.sin(angles).T
    out = np.empty((angles.shape[0], 3, 3))
    out[:, 0, 0] = cy * cp
    out[:, 0, 1] = cy * sp * sr - sy * cr
    out[:, 0, 2] = cy * sp * cr + sy * sr
    out[:, 1, 0] = sy * cp
    out[:, 1, 1] = sy * sp * sr + cy * cr
    out[:, 1, 2] = sy * sp * cr - cy * sr
    out[:, 2, 0] = -sp
    out[:, 2, 1] = cp * sr
    out[:, 2, 2] = cp * cr
    return out


def rotation_matrix(rpy: ArrayLike) -> Rotation:
    """Rotation matrix Rz(yaw)·Ry(pitch)·Rx(roll) for one (3,) roll, pitch, yaw in rad."""
    return rotation_matrices(rpy)[0]


def euler_from_matrices(rotations: ArrayLike) -> NDArray[np.float64]:
    """Roll, pitch, yaw (N, 3) in rad of (N, 3, 3) rotation matrices, pitch in [-pi/2, pi/2]."""
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)


def euler_from_matrix(rotation: ArrayLike) -> Vector3:
    """Roll, pitch, yaw (rad) of a rotation matrix, pitch in [-pi/2, pi/2]."""
    return euler_from_matrices(rotation)[0]


def quaternion_from_euler(rpy: ArrayLike) -> Quaternion:
    """Unit quaternion [x, y, z, w] of roll, pitch, yaw in rad (same rotation as `rotation_matrix`)."""
    roll, pitch, yaw = np.asarray(rpy, dtype=np.float64).tolist()
    return np.array(quaternion_xyzw(roll, pitch, yaw))


def quaternion_xyzw(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """`quaternion_from_euler` on Python floats, for one pose a cycle (no array: ~1 µs, not ~8)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def euler_from_quaternion(quaternion: ArrayLike) -> Vector3:
    """Roll, pitch, yaw (rad) of a quaternion [x, y, z, w]; it need not be normalised."""
    x, y, z, w = (np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)).tolist()
    matrix = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return euler_from_matrix(matrix)


def pose_to_display(pose: ArrayLike) -> NDArray[np.float64]:
    """Pose(s) in mm and rad -> mm and degrees, for files and CLI output; (6,) or (N, 6)."""
    out = np.array(pose, dtype=np.float64)
    with np.errstate(over="ignore"):  # an angle beyond ~3e306 rad shows as inf degrees
        out[..., 3:] = np.degrees(out[..., 3:])
    return out


def pose_from_display(values: ArrayLike) -> NDArray[np.float64]:
    """Pose(s) in mm and degrees (files, CLI) -> mm and rad; (6,) or (N, 6)."""
    out = np.array(values, dtype=np.float64)
    out[..., 3:] = np.radians(out[..., 3:])
    return out


def transform_points(pose: ArrayLike, points: ArrayLike) -> Points:
    """Points (M, 3) given in the platform frame, expressed in the base frame at `pose` (mm, rad)."""
    p = np.asarray(pose, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ rotation_matrix(p[3:]).T + p[:3]
