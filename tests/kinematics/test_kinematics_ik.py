"""Inverse kinematics: eqs. 1–3 against a hand computation, the stroke check and the workspace corners."""

from __future__ import annotations

import itertools

import numpy as np

from kinematics import (
    inverse_kinematics,
    lengths_from_readings,
    load_geometry,
    readings_for_pose,
    rotation_matrix,
)
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def test_ik_matches_the_vector_chain_leg_by_leg() -> None:
    pose = np.array([12.0, -30.0, 1700.0, 0.05, -0.03, 0.1])
    result = inverse_kinematics(GEOMETRY, pose)
    rotation = rotation_matrix(pose[3:])
    for i in range(6):
        vector = rotation @ GEOMETRY.platform[i] + pose[:3] - GEOMETRY.base[i]
        np.testing.assert_allclose(result.leg_vectors[0, i], vector, atol=1e-12)
        assert abs(result.lengths[0, i] - np.linalg.norm(vector)) < 1e-9
        assert abs(result.readings[0, i] - (np.linalg.norm(vector) - GEOMETRY.offset[i])) < 1e-9
    np.testing.assert_allclose(lengths_from_readings(GEOMETRY, result.readings[0]), result.lengths[0], atol=1e-9)


def test_every_workspace_corner_lies_within_stroke() -> None:
    corners = np.array([np.where(np.array(c, bool), GEOMETRY.workspace_max, GEOMETRY.workspace_min)
                        for c in itertools.product((0, 1), repeat=6)])
    result = inverse_kinematics(GEOMETRY, corners)
    assert result.readings.shape == (64, 6)
    assert result.within_stroke.all()


def test_unreachable_pose_is_flagged_per_leg() -> None:
    result = inverse_kinematics(GEOMETRY, [0, 0, 3000.0, 0, 0, 0])
    assert not result.within_stroke.any()


def test_compiled_single_pose_ik_matches_the_vectorised_one() -> None:
    rng = np.random.default_rng(2)
    for pose in rng.uniform(GEOMETRY.workspace_min, GEOMETRY.workspace_max, (20, 6)):
        readings, inside = readings_for_pose(GEOMETRY, pose)
        np.testing.assert_allclose(readings, inverse_kinematics(GEOMETRY, pose).readings[0], atol=1e-9)
        assert inside
    assert not readings_for_pose(GEOMETRY, [0, 0, 3000.0, 0, 0, 0])[1]
