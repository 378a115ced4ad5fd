"""FK(IK(x)) == x over the workspace, warm and cold, and the typed failures of forward kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings

from kinematics import (
    FKError,
    FKSettings,
    Geometry,
    forward_kinematics,
    forward_kinematics_batch,
    geometry_from_vector,
    load_geometry,
    parameter_vector,
    raise_for_batch,
    readings_from_poses,
)
from tests.helpers import DEFAULT_GEOMETRY
from tests.kinematics_strategies import workspace_poses

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
POSITION_TOL = 1e-9  # mm
ANGLE_TOL = 1e-9  # rad


def assert_pose_close(actual: np.ndarray, expected: np.ndarray) -> None:
    np.testing.assert_allclose(actual[..., :3], expected[..., :3], rtol=0, atol=POSITION_TOL)
    np.testing.assert_allclose(actual[..., 3:], expected[..., 3:], rtol=0, atol=ANGLE_TOL)


@settings(max_examples=300, deadline=None)
@given(workspace_poses(GEOMETRY))
def test_fk_of_ik_is_identity_from_cold_start(pose: np.ndarray) -> None:
    readings = readings_from_poses(GEOMETRY, pose)[0]
    assert_pose_close(forward_kinematics(GEOMETRY, readings), pose)


@settings(max_examples=300, deadline=None)
@given(workspace_poses(GEOMETRY))
def test_fk_of_ik_is_identity_from_warm_start(pose: np.ndarray) -> None:
    readings = readings_from_poses(GEOMETRY, pose)[0]
    guess = pose + np.array([1.0, -1.0, 1.0, *np.radians([0.1, -0.1, 0.1])])
    assert_pose_close(forward_kinematics(GEOMETRY, readings, guess), pose)


def test_fk_holds_for_a_perturbed_geometry_with_scale_errors() -> None:
    rng = np.random.default_rng(3)
    vector = parameter_vector(GEOMETRY) + np.tile([1, 1, 1, 1, 1, 1, 1, 0.001], 6) * rng.normal(size=48)
    true = geometry_from_vector(GEOMETRY, vector)
    poses = rng.uniform(true.workspace_min, true.workspace_max, (500, 6))
    result = forward_kinematics_batch(true, readings_from_poses(true, poses))
    assert result.ok.all()
    assert_pose_close(result.poses, poses)


def test_batch_matches_single_and_reports_failures_per_pose() -> None:
    rng = np.random.default_rng(7)
    poses = rng.uniform(GEOMETRY.workspace_min, GEOMETRY.workspace_max, (50, 6))
    readings = readings_from_poses(GEOMETRY, poses)
    readings[17, 2] = -5.0  # outside stroke
    result = forward_kinematics_batch(GEOMETRY, readings)
    assert result.status[17] != 0 and result.ok.sum() == 49
    for i in (0, 16, 18, 49):
        assert_pose_close(result.poses[i], forward_kinematics(GEOMETRY, readings[i]))
    with pytest.raises(FKError, match=r"pose 17 of 50.*leg 3 reads -5.000 mm"):
        raise_for_batch(GEOMETRY, result, readings)


def test_reading_outside_stroke_raises_typed_error_naming_the_leg() -> None:
    readings = readings_from_poses(GEOMETRY, GEOMETRY.home)[0]
    readings[4] = GEOMETRY.stroke[4, 1] + 1.0
    with pytest.raises(FKError, match="outside the stroke") as caught:
        forward_kinematics(GEOMETRY, readings)
    assert "leg 5" in str(caught.value) and caught.value.iterations == 0


def test_non_finite_reading_raises() -> None:
    readings = readings_from_poses(GEOMETRY, GEOMETRY.home)[0]
    readings[0] = np.nan
    with pytest.raises(FKError, match="not finite"):
        forward_kinematics(GEOMETRY, readings)


def test_far_guess_without_enough_iterations_does_not_converge() -> None:
    corner = GEOMETRY.workspace_max.copy()
    readings = readings_from_poses(GEOMETRY, corner)[0]
    far = GEOMETRY.home + np.array([600.0, -600.0, 400.0, 0.5, -0.5, 0.5])
    with pytest.raises(FKError, match="no convergence") as caught:
        forward_kinematics(GEOMETRY, readings, far, FKSettings(max_iterations=3))
    assert caught.value.iterations == 3
    assert np.isfinite(caught.value.condition)


def test_guess_below_the_base_finds_the_mirror_mode_and_is_rejected() -> None:
    readings = readings_from_poses(GEOMETRY, GEOMETRY.home)[0]
    mirror_guess = GEOMETRY.home * np.array([1, 1, -1, 1, 1, 1])
    with pytest.raises(FKError, match="plausibility envelope"):
        forward_kinematics(GEOMETRY, readings, mirror_guess)


def degenerate_geometry() -> Geometry:
    """All platform joints at one point: the rotation columns of the leg Jacobian vanish."""
    vector = parameter_vector(GEOMETRY).reshape(6, 8)
    vector[:, 3:6] = 0.0
    return geometry_from_vector(GEOMETRY, vector.reshape(-1))


def test_singular_configuration_raises_with_condition_number() -> None:
    geometry = degenerate_geometry()
    readings = readings_from_poses(geometry, geometry.home + np.array([5.0, 0, 0, 0, 0, 0]))[0]
    with pytest.raises(FKError, match="singular") as caught:
        forward_kinematics(geometry, readings)
    assert caught.value.condition > 1e8


def test_wrong_number_of_readings_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="six readings"):
        forward_kinematics(GEOMETRY, np.zeros(5))


def test_parallel_and_serial_batches_agree() -> None:
    from kinematics.fk import PARALLEL_BATCH

    rng = np.random.default_rng(9)
    poses = rng.uniform(GEOMETRY.workspace_min, GEOMETRY.workspace_max, (PARALLEL_BATCH + 10, 6))
    readings = readings_from_poses(GEOMETRY, poses)
    parallel = forward_kinematics_batch(GEOMETRY, readings)
    serial = forward_kinematics_batch(GEOMETRY, readings[: PARALLEL_BATCH - 1])
    assert parallel.ok.all() and serial.ok.all()
    np.testing.assert_array_equal(parallel.poses[: PARALLEL_BATCH - 1], serial.poses)
    assert_pose_close(parallel.poses, poses)
