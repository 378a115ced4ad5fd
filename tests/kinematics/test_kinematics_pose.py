"""Pose conventions: Z-Y-X Euler angles, their inverse, quaternions, display units."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kinematics import (
    euler_from_matrix,
    euler_from_quaternion,
    pose_from_display,
    pose_to_display,
    quaternion_from_euler,
    rotation_matrix,
    transform_points,
)

ANGLES = st.tuples(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.0, 3.0)).map(np.array)


def rx(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def ry(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rz(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@settings(max_examples=200, deadline=None)
@given(ANGLES)
def test_rotation_is_rz_ry_rx_and_inverts(rpy: np.ndarray) -> None:
    expected = rz(rpy[2]) @ ry(rpy[1]) @ rx(rpy[0])
    np.testing.assert_allclose(rotation_matrix(rpy), expected, atol=1e-12)
    np.testing.assert_allclose(rotation_matrix(euler_from_matrix(expected)), expected, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(ANGLES)
def test_quaternion_is_the_same_rotation(rpy: np.ndarray) -> None:
    x, y, z, w = quaternion_from_euler(rpy)
    from_quaternion = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    np.testing.assert_allclose(from_quaternion, rotation_matrix(rpy), atol=1e-12)
    np.testing.assert_allclose(rotation_matrix(euler_from_quaternion([x, y, z, w])), rotation_matrix(rpy), atol=1e-12)


def test_display_units_are_degrees_and_round_trip() -> None:
    pose = np.array([1.0, 2.0, 3.0, np.pi / 2, -np.pi / 4, np.pi])
    np.testing.assert_allclose(pose_to_display(pose), [1, 2, 3, 90, -45, 180])
    np.testing.assert_allclose(pose_from_display(pose_to_display(np.stack([pose, pose]))), np.stack([pose, pose]))


def test_transform_points_applies_rotation_then_translation() -> None:
    pose = np.array([10.0, 0.0, 5.0, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(transform_points(pose, [[1.0, 0.0, 0.0]]), [[10.0, 1.0, 5.0]], atol=1e-12)
