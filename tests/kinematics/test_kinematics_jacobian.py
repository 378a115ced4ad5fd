"""The error Jacobian J_G against central finite differences of FK, for every parameter of the 48 model."""

from __future__ import annotations

import numpy as np

from kinematics import (
    PARAMETER_NAMES,
    error_jacobian,
    forward_kinematics_batch,
    geometry_from_vector,
    leg_jacobian,
    load_geometry,
    parameter_vector,
    readings_from_poses,
    scaled_condition,
)
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def test_error_jacobian_matches_central_differences_for_all_48_parameters() -> None:
    rng = np.random.default_rng(11)
    poses = rng.uniform(GEOMETRY.workspace_min, GEOMETRY.workspace_max, (4, 6))
    readings = readings_from_poses(GEOMETRY, poses)
    analytic = error_jacobian(GEOMETRY, poses, readings)
    assert analytic.shape == (4, 6, 48)
    nominal = parameter_vector(GEOMETRY)
    for j, name in enumerate(PARAMETER_NAMES):
        step = 1e-7 if name.endswith(".scale") else 1e-4
        shifted = []
        for sign in (1.0, -1.0):
            vector = nominal.copy()
            vector[j] += sign * step
            result = forward_kinematics_batch(geometry_from_vector(GEOMETRY, vector), readings, poses)
            assert result.ok.all()
            shifted.append(result.poses)
        numeric = (shifted[0] - shifted[1]) / (2 * step)
        scale = np.abs(numeric).max()
        assert np.abs(analytic[:, :, j] - numeric).max() <= 1e-6 * scale, name


def test_leg_jacobian_matches_finite_differences_of_ik() -> None:
    pose = np.array([30.0, -20.0, 1750.0, 0.04, 0.02, -0.06])
    analytic = leg_jacobian(GEOMETRY, pose)
    numeric = np.empty((6, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = 1e-6
        up = readings_from_poses(GEOMETRY, pose + step)[0]
        down = readings_from_poses(GEOMETRY, pose - step)[0]
        numeric[:, k] = (up - down) / 2e-6
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6)


def test_default_geometry_is_well_conditioned_everywhere_in_its_workspace() -> None:
    rng = np.random.default_rng(5)
    poses = rng.uniform(GEOMETRY.workspace_min, GEOMETRY.workspace_max, (200, 6))
    assert max(scaled_condition(GEOMETRY, p) for p in poses) < 10.0
