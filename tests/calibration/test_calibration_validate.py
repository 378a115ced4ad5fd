"""k-fold validation (paper Table 4/5 layout) and pose errors on simulated data with a known truth."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.poses import random_poses
from calibration.simulate import perturbed_geometry, simulate_samples
from calibration.validate import (
    cross_validate,
    error_row,
    fold_indices,
    improvement,
    pose_errors,
    rotation_angles,
)
from kinematics import Geometry, default_geometry_path, load_geometry, readings_from_poses


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_cross_validation_reports_nominal_42_and_48_with_improvements(geometry: Geometry) -> None:
    rng = np.random.default_rng(8)
    truth = perturbed_geometry(geometry, 0.5, rng)
    samples = simulate_samples(truth, random_poses(geometry, 60, rng), 0.02, rng)
    report = cross_validate(geometry, samples, ("42", "48"), folds=4)
    nominal, m42, m48 = report.rows
    assert (nominal.label, m42.label, m48.label) == ("nominal", "42 parameters", "48 parameters")
    assert nominal.samples == m48.samples == 60 and report.folds == 4
    assert m48.position_sum < m42.position_sum < 0.5 * nominal.position_sum
    assert m48.orientation_sum < 0.5 * nominal.orientation_sum
    text = report.table()
    for words in ("nominal parameters", "estimated (48 parameters)", "improvement %", "ΣRMS_p", "ΣRMS_o"):
        assert words in text
    assert report.to_dict()["rows"][2]["sum_position_mm"] == pytest.approx(m48.position_sum)


def test_pose_errors_are_zero_for_the_truth_and_nan_where_fk_fails(geometry: Geometry) -> None:
    poses = random_poses(geometry, 10, np.random.default_rng(9))
    readings = readings_from_poses(geometry, poses)
    np.testing.assert_allclose(pose_errors(geometry, readings, poses), 0.0, atol=1e-8)
    readings[3, 2] = 5000.0  # past the stroke
    errors = pose_errors(geometry, readings, poses)
    assert np.isnan(errors[3]).all() and np.isfinite(np.delete(errors, 3, axis=0)).all()
    row = error_row("x", errors)
    assert row.samples == 9


def test_rotation_angle_of_a_pure_yaw_error() -> None:
    errors = np.array([[0, 0, 0, 0, 0, 1e-4]])
    poses = np.array([[0, 0, 1800, 0.1, 0.2, 0.3]])
    assert rotation_angles(errors, poses)[0] == pytest.approx(1e-4)


def test_folds_partition_the_samples() -> None:
    parts = fold_indices(23, 5, seed=1)
    assert len(parts) == 5 and sorted(np.concatenate(parts).tolist()) == list(range(23))
    assert len(fold_indices(3, 10)) == 3
    with pytest.raises(CalibrationError, match="at least 2 folds"):
        fold_indices(10, 1)
    assert improvement(4.0, 1.0) == pytest.approx(75.0)
