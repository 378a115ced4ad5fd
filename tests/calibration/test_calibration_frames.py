"""Kabsch frame fits: exact recovery, covariance against Monte Carlo, CMM registration, bad ball sets."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.frames import cmm_to_base, fit_pose, fit_poses, measure_platform, register_base
from calibration.poses import random_poses
from kinematics import Geometry, default_geometry_path, load_geometry, transform_points


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_exact_balls_give_the_pose_back(geometry: Geometry) -> None:
    for pose in random_poses(geometry, 20, np.random.default_rng(2)):
        fit = fit_pose(geometry.balls_platform, transform_points(pose, geometry.balls_platform), 0.01)
        np.testing.assert_allclose(fit.pose, pose, rtol=0, atol=1e-9)
        assert fit.rms < 1e-9


def test_covariance_matches_monte_carlo(geometry: Geometry) -> None:
    rng = np.random.default_rng(3)
    pose = np.array([120.0, -80.0, 1700.0, 0.1, -0.12, 0.15])
    sigma = 0.05
    exact = transform_points(pose, geometry.balls_platform)
    fits = fit_poses(geometry.balls_platform, exact + rng.normal(0, sigma, (5000, *exact.shape)), sigma)
    predicted = fit_pose(geometry.balls_platform, exact, sigma).covariance
    np.testing.assert_allclose(np.std(fits.poses - pose, axis=0), np.sqrt(np.diag(predicted)), rtol=0.05)
    assert np.all(np.abs(np.mean(fits.poses, axis=0) - pose) < 4 * np.sqrt(np.diag(predicted) / 5000))
    # rms residual of M balls and 6 fitted values: sigma·sqrt((3M − 6)/M)
    m = len(geometry.balls_platform)
    assert np.sqrt(np.mean(fits.rms**2)) == pytest.approx(sigma * np.sqrt((3 * m - 6) / m), rel=0.03)


def test_registration_maps_cmm_points_into_the_base_frame(geometry: Geometry) -> None:
    cmm_pose = np.array([5000.0, -3000.0, 200.0, 0.01, -0.02, 2.5])  # base frame in the CMM frame
    platform_pose = np.array([30.0, 40.0, 1820.0, 0.05, 0.02, -0.1])
    base_cmm = transform_points(cmm_pose, geometry.balls_base)
    platform_cmm = transform_points(cmm_pose, transform_points(platform_pose, geometry.balls_platform))
    registration = register_base(geometry, base_cmm, 0.01)
    np.testing.assert_allclose(registration.pose, cmm_pose, atol=1e-9)
    np.testing.assert_allclose(cmm_to_base(registration, base_cmm), geometry.balls_base, atol=1e-9)
    fit = measure_platform(geometry, platform_cmm, registration, 0.01)
    np.testing.assert_allclose(fit.pose, platform_pose, atol=1e-9)


def test_too_few_collinear_or_mismatched_balls_are_refused() -> None:
    with pytest.raises(CalibrationError, match="at least three"):
        fit_pose(np.zeros((2, 3)), np.zeros((2, 3)), 0.01)
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(CalibrationError, match="collinear"):
        fit_pose(line, line, 0.01)
    tri = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]])
    with pytest.raises(CalibrationError, match="do not match"):
        fit_pose(tri, np.zeros((4, 3)), 0.01)
    with pytest.raises(CalibrationError, match="NaN"):
        fit_pose(tri, np.full((3, 3), np.nan), 0.01)
