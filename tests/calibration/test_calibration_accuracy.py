"""Predicted accuracy: the 95 % radius against closed forms and Monte-Carlo, the propagation against real FK, and
honest σ against the simulator's hidden truth, with the actual errors from a pose solver written here."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from calibration import (
    CalibrationError,
    identify,
    perturbed_geometry,
    pose_errors,
    random_poses,
    rotation_angles,
    simulate_samples,
)
from calibration.accuracy import (
    INSIDE,
    MAP_COLUMNS,
    OUTSIDE_STROKE,
    OUTSIDE_WORKSPACE,
    gaussian_radius,
    predict_accuracy,
)
from kinematics import (
    Geometry,
    geometry_from_vector,
    load_geometry,
    parameter_indices,
    parameter_vector,
    readings_from_poses,
)
from tests.helpers import REPO_ROOT

ARCSEC = np.degrees(1.0) * 3600.0


@pytest.mark.parametrize(("eigenvalues", "exact"), [
    ((1.0, 1.0, 1.0), np.sqrt(chi2.ppf(0.95, 3))),
    ((1.0, 0.0, 0.0), np.sqrt(chi2.ppf(0.95, 1))),
    ((2.0, 2.0, 0.0), np.sqrt(2.0 * chi2.ppf(0.95, 2))),
])
def test_the_95_radius_matches_the_closed_forms(eigenvalues: tuple[float, ...], exact: float) -> None:
    q = Rotation.from_rotvec([0.3, -0.7, 1.1]).as_matrix()
    cov = q @ np.diag(eigenvalues) @ q.T
    assert gaussian_radius(cov[None])[0] == pytest.approx(exact, rel=1e-6)


def test_the_95_radius_holds_95_percent_of_monte_carlo_draws() -> None:
    rng = np.random.default_rng(11)
    for eigenvalues in ((1.0, 0.1, 0.01), (9.0, 1.0, 1e-4), (1.0, 0.5, 0.25)):
        q = Rotation.random(random_state=rng).as_matrix()
        cov = q @ np.diag(eigenvalues) @ q.T
        radius = gaussian_radius(cov[None])[0]
        draws = rng.multivariate_normal(np.zeros(3), cov, 400_000)
        inside = np.mean(np.linalg.norm(draws, axis=1) <= radius)
        assert inside == pytest.approx(0.95, abs=0.002)  # binomial σ 0.00034
        # neither the isotropic nor the one-direction formula: the shape matters
        assert 1.6139 * np.sqrt(sum(eigenvalues)) < radius < 1.9600 * np.sqrt(sum(eigenvalues))


@pytest.fixture(scope="module")
def nominal() -> Geometry:
    return load_geometry(REPO_ROOT / "configs" / "default.toml")


def _calibrated(nominal: Geometry, seed: int, ball_sigma_mm: float, poses: int = 40) -> tuple[Geometry, Geometry]:
    rng = np.random.default_rng(seed)
    truth = perturbed_geometry(nominal, nominal.tolerance.joint, rng)
    result = identify(nominal, simulate_samples(truth, random_poses(nominal, poses, rng), ball_sigma_mm, rng))
    return truth, result.geometry


def test_the_propagated_covariance_is_that_of_real_fk_errors(nominal: Geometry) -> None:
    _, calibrated = _calibrated(nominal, 5, 0.01)
    assert calibrated.covariance is not None
    pose = np.array([120.0, -80.0, 1700.0, np.radians(6.0), np.radians(-4.0), np.radians(8.0)])
    predicted = predict_accuracy(calibrated, pose[None])
    rng = np.random.default_rng(6)
    cov = calibrated.covariance
    draws = rng.multivariate_normal(np.zeros(len(cov.names)), cov.matrix, 3000)
    errors = []
    for delta in draws:
        vector = parameter_vector(calibrated)
        vector[parameter_indices(cov.names)] -= delta  # a truth ρ = ρ̂ − δ: FK with ρ̂ from the truth's readings errs by +J·δ
        truth = geometry_from_vector(calibrated, vector)
        errors.append(pose_errors(calibrated, readings_from_poses(truth, pose[None]), pose[None])[0])
    e = np.array(errors)
    assert np.all(np.isfinite(e))
    sample_position = np.cov(e[:, :3].T)
    np.testing.assert_allclose(np.sqrt(np.diag(sample_position)) * 1000, predicted.sigma_axes_um[0], rtol=0.08)
    angles = rotation_angles(e, np.repeat(pose[None], len(e), axis=0)) * ARCSEC
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(predicted.sigma_orientation_arcsec[0], rel=0.08)


def _independent_pose_errors(truth: Geometry, calibrated: Geometry, poses: np.ndarray) -> np.ndarray:
    """|Δp| mm and rotation angle rad (N, 2) of FK(calibrated; true readings) − poses, by a Newton solve here.

    Its own rotations (scipy's intrinsic ZYX), its own leg lengths, its own finite-difference Newton iteration in
    (position offset, rotation vector) about the true pose: nothing of the project's kinematics.
    """
    rotations = Rotation.from_euler("ZYX", poses[:, [5, 4, 3]])

    def lengths(geometry: Geometry, moved: Rotation, position: np.ndarray) -> np.ndarray:
        points = np.einsum("nij,kj->nki", moved.as_matrix(), np.array(geometry.platform)) + position[:, None, :]
        return np.asarray(np.linalg.norm(points - geometry.base, axis=2))

    readings = (lengths(truth, rotations, poses[:, :3]) - truth.offset) / (1.0 + truth.scale)
    wanted = calibrated.offset + (1.0 + calibrated.scale) * readings

    def residual(x: np.ndarray) -> np.ndarray:
        return lengths(calibrated, Rotation.from_rotvec(x[:, 3:]) * rotations, poses[:, :3] + x[:, :3]) - wanted

    x = np.zeros((len(poses), 6))
    for _ in range(8):
        r = residual(x)
        step = 1e-6
        jac = np.stack([(residual(x + step * np.eye(6)[k]) - r) / step for k in range(6)], axis=2)
        x = x - np.linalg.solve(jac, r[:, :, None])[:, :, 0]
    assert np.max(np.abs(residual(x))) < 1e-9
    return np.column_stack([np.linalg.norm(x[:, :3], axis=1), np.linalg.norm(x[:, 3:], axis=1)])


def _check_honest(nominal: Geometry, seeds: tuple[int, ...], ball_sigma_mm: float) -> None:
    ratios_p, ratios_o, within_p, within_o = [], [], [], []
    for seed in seeds:
        truth, calibrated = _calibrated(nominal, seed, ball_sigma_mm)
        poses = random_poses(nominal, 200, np.random.default_rng([seed, 77]), margin_mm=0.0)
        predicted = predict_accuracy(calibrated, poses)
        assert predicted.inside.all()
        actual = _independent_pose_errors(truth, calibrated, poses)
        ratios_p.append(actual[:, 0] * 1000 / predicted.sigma_position_um)
        ratios_o.append(actual[:, 1] * ARCSEC / predicted.sigma_orientation_arcsec)
        within_p.append(actual[:, 0] * 1000 <= predicted.bound95_position_um())
        within_o.append(actual[:, 1] * ARCSEC <= predicted.bound95_orientation_arcsec())
    rms = [float(np.sqrt(np.mean(np.concatenate(r) ** 2))) for r in (ratios_p, ratios_o)]
    share = [float(np.mean(np.concatenate(w))) for w in (within_p, within_o)]
    print(f"{nominal.name}: RMS actual/predicted position {rms[0]:.3f}, orientation {rms[1]:.3f}; within the 95 % "
          f"bound {share[0]:.1%}, {share[1]:.1%}; per truth "
          + ", ".join(f"{np.sqrt(np.mean(r**2)):.2f}" for r in ratios_p + ratios_o))
    for ratios in (ratios_p, ratios_o):
        assert 0.6 <= np.sqrt(np.mean(np.concatenate(ratios) ** 2)) <= 1.6
    for within in (within_p, within_o):
        assert np.mean(np.concatenate(within)) >= 0.85


def test_predicted_sigma_is_honest_on_the_hidden_truth(nominal: Geometry) -> None:
    _check_honest(nominal, (0, 1, 2), 0.01)


def test_predicted_sigma_is_honest_on_the_precision_rig() -> None:
    _check_honest(load_geometry(REPO_ROOT / "configs" / "precision-100.toml"), (0, 1, 2), 0.001)


def test_outside_poses_are_reported_not_extrapolated(nominal: Geometry) -> None:
    _, calibrated = _calibrated(nominal, 3, 0.01)
    beyond_box = calibrated.workspace_max + np.array([10.0, 0, 0, 0, 0, 0])
    corner = calibrated.workspace_max.copy()
    readings = readings_from_poses(calibrated, np.stack([calibrated.home, corner]))
    tight = np.column_stack([readings.min(axis=0) - 1.0, readings[0] + 1.0])  # home fits, the corner does not
    narrow = replace(calibrated, stroke=tight)
    result = predict_accuracy(narrow, np.stack([calibrated.home, beyond_box, corner]))
    assert result.status == (INSIDE, OUTSIDE_WORKSPACE, OUTSIDE_STROKE)
    assert np.isfinite(result.sigma_position_um[0]) and np.all(np.isnan(result.sigma_position_um[1:]))
    assert np.all(np.isnan(result.bound95_orientation_arcsec()[1:]))


def test_a_geometry_without_covariance_is_refused(nominal: Geometry) -> None:
    with pytest.raises(CalibrationError, match="carries no parameter covariance"):
        predict_accuracy(nominal, nominal.home[None])


def test_map_columns_are_the_documented_ones() -> None:
    text = (REPO_ROOT / "docs" / "calibration.md").read_text()
    assert ",".join(MAP_COLUMNS) in text.replace("\n", "").replace(" ", "")
    assert list(MAP_COLUMNS[:13]) == next(csv.reader(["x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg,sigma_x_um,"
                                                      "sigma_y_um,sigma_z_um,sigma_pos_um,sigma_ori_arcsec,"
                                                      "bound95_pos_um,bound95_ori_arcsec"]))
