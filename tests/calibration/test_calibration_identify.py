"""Identification recovers a known truth: noiseless to 1e-6 mm, noisy to the Cramér–Rao floor; clear errors."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from calibration.errors import CalibrationError, IdentifiabilityError
from calibration.frames import pose_covariances
from calibration.identify import estimation_error, identify
from calibration.initial import inverse_identify
from calibration.model import ParameterModel
from calibration.poses import factorial_poses, random_poses
from calibration.report import parameter_table, summary, to_dict
from calibration.residuals import forward_jacobian, forward_residual, inverse_residual
from calibration.samples import SampleSet
from calibration.simulate import perturbed_geometry, simulate_samples
from calibration.study.runner import study_geometry
from calibration.validate import cramer_rao, pose_errors
from kinematics import (
    Geometry,
    default_geometry_path,
    load_geometry,
    parameter_sigmas,
    parameter_vector,
    readings_from_poses,
)


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


@pytest.fixture(scope="module")
def corners(geometry: Geometry) -> np.ndarray:
    return factorial_poses(geometry)


def assert_recovered(truth: Geometry, found: Geometry) -> None:
    error = parameter_vector(found) - parameter_vector(truth)
    lengths = np.delete(error, np.s_[7::8])
    assert np.max(np.abs(lengths)) < 1e-6, f"joint/offset error {np.max(np.abs(lengths)):.3g} mm"
    assert np.max(np.abs(error[7::8])) < 1e-9, f"scale error {np.max(np.abs(error[7::8])):.3g}"


@pytest.mark.parametrize("model", ["42", "48"])
@pytest.mark.parametrize("start", ["inverse", "nominal"])
def test_noiseless_samples_recover_every_parameter(geometry: Geometry, corners: np.ndarray, model: str,
                                                   start: str) -> None:
    rng = np.random.default_rng(11 if model == "42" else 12)
    truth = perturbed_geometry(geometry, 1.0, rng, model)  # 42: scales stay nominal, as that model assumes
    samples = simulate_samples(truth, corners, 0.0, rng)
    result = identify(geometry, samples, model, prior=False, start=start)
    assert_recovered(truth, result.geometry)
    assert len(result.names) == int(model) and result.observability.rank == int(model)
    assert result.chi2 < 1e-12


def test_inverse_method_alone_recovers_noiseless_truth(geometry: Geometry, corners: np.ndarray) -> None:
    rng = np.random.default_rng(13)
    truth = perturbed_geometry(geometry, 1.0, rng)
    samples = simulate_samples(truth, corners, 0.0, rng)
    model = ParameterModel.build(geometry, "48", prior=False)
    assert_recovered(truth, model.geometry(inverse_identify(model, samples)))
    assert np.max(np.abs(inverse_residual(model.full(model.x0())[model.mask], model, samples))) > 0.01


def test_named_subset_leaves_the_rest_nominal(geometry: Geometry, corners: np.ndarray) -> None:
    rng = np.random.default_rng(14)
    truth = perturbed_geometry(geometry, 1.0, rng, "leg*.offset,leg3.base.*")
    samples = simulate_samples(truth, corners, 0.0, rng)
    result = identify(geometry, samples, "leg*.offset,leg3.base.*", prior=False)
    assert result.names == ("leg1.offset", "leg2.offset", "leg3.base.x", "leg3.base.y", "leg3.base.z",
                            "leg3.offset", "leg4.offset", "leg5.offset", "leg6.offset")
    assert_recovered(truth, result.geometry)


def _crb_trials(geometry: Geometry, poses: np.ndarray, prior: bool, deviation: float, noise: float,
                trials: int) -> tuple[float, float]:
    nominal = study_geometry(geometry, deviation**2) if prior else geometry
    validation = random_poses(geometry, 100, np.random.default_rng(99))
    squares = []
    for trial in range(trials):
        rng = np.random.default_rng([7, trial])
        truth = perturbed_geometry(geometry, deviation, rng)
        result = identify(nominal, simulate_samples(truth, poses, noise, rng), "48", prior=prior)
        errors = pose_errors(result.geometry, readings_from_poses(truth, validation), validation)
        squares.append(np.sum(errors[:, :3] ** 2, axis=1))
    floor = cramer_rao(nominal, poses, pose_covariances(geometry.balls_platform, poses, noise), validation, "48",
                       parameter_sigmas(nominal) if prior else None)
    return float(np.sqrt(np.mean(squares))), floor.position_mm


@pytest.mark.parametrize(("prior", "deviation", "noise"), [(False, 0.3, 0.05), (True, 0.1, 0.3)])
def test_validation_position_error_reaches_the_cramer_rao_floor(geometry: Geometry, corners: np.ndarray,
                                                                prior: bool, deviation: float, noise: float) -> None:
    measured, predicted = _crb_trials(geometry, corners, prior, deviation, noise, trials=20)
    assert measured == pytest.approx(predicted, rel=0.2), f"{measured:.4g} mm vs Cramér–Rao {predicted:.4g} mm"


def test_prior_keeps_poorly_observable_parameters_near_nominal(geometry: Geometry) -> None:
    poses = random_poses(geometry, 30, np.random.default_rng(20))
    nominal = study_geometry(geometry, 0.01)  # tolerance = the true deviation sigma, 0.1 mm
    start, with_prior, without = [], [], []
    for trial in range(5):
        rng = np.random.default_rng([21, trial])
        truth = perturbed_geometry(geometry, 0.1, rng)
        samples = simulate_samples(truth, poses, 1.0, rng)  # 1 mm ball noise: far above the deviations
        start.append(np.mean(estimation_error(truth, geometry) ** 2))
        with_prior.append(np.mean(estimation_error(truth, identify(nominal, samples).geometry) ** 2))
        without.append(np.mean(estimation_error(truth, identify(nominal, samples, prior=False).geometry) ** 2))
    rms = {k: float(np.sqrt(np.mean(v))) for k, v in (("start", start), ("prior", with_prior), ("plain", without))}
    assert rms["prior"] < rms["start"] < rms["plain"], rms
    assert rms["plain"] > 3 * rms["start"], rms


def test_robust_loss_names_and_down_weights_the_outliers(geometry: Geometry, corners: np.ndarray) -> None:
    rng = np.random.default_rng(30)
    truth = perturbed_geometry(geometry, 0.5, rng)
    clean = simulate_samples(truth, corners, 0.02, rng)
    poses = clean.poses.copy()
    bad = [5, 17, 40]
    poses[bad, 0] += 3.0  # three CMM blunders of 3 mm
    dirty = replace(clean, poses=poses, extra={"pose_id": tuple(f"P{i}" for i in range(len(poses)))})
    plain = identify(geometry, dirty)
    robust = identify(geometry, dirty, robust="soft_l1")
    huber = identify(geometry, dirty, robust="huber")
    for result in (robust, huber):
        down = sorted(o.index for o in result.outliers if o.weight < 0.5)
        assert down == bad
        assert {o.label for o in result.outliers if o.index in bad} == {f"sample {i} (pose_id=P{i})" for i in bad}
        assert "down-weighted" in summary(result)
    assert set(bad) <= {o.index for o in plain.outliers} and all(o.weight == 1.0 for o in plain.outliers)
    reference = identify(geometry, clean)

    def rms(r: Geometry) -> float:
        return float(np.sqrt(np.mean(estimation_error(truth, r) ** 2)))

    assert rms(robust.geometry) < 0.5 * rms(plain.geometry)
    assert rms(robust.geometry) < 1.5 * rms(reference.geometry)


def test_repeated_pose_cannot_tell_offset_from_scale(geometry: Geometry) -> None:
    pose = np.array([0.0, 0.0, 1800.0, 0.0, 0.0, 0.0])
    poses = np.repeat(pose[None], 12, axis=0)
    samples = simulate_samples(geometry, poses, 0.0, np.random.default_rng(0))
    with pytest.raises(IdentifiabilityError) as caught:
        identify(geometry, samples, "leg1.offset,leg1.scale", prior=False)
    text = str(caught.value)
    assert "leg1.offset" in text and "leg1.scale" in text and "rank 1" in text and "Fix:" in text


def test_too_few_samples_for_the_parameter_count(geometry: Geometry, corners: np.ndarray) -> None:
    samples = simulate_samples(geometry, corners[:7], 0.01, np.random.default_rng(0))
    with pytest.raises(IdentifiabilityError, match=r"7 samples give 42 equations for 48 parameters; need at least 8"):
        identify(geometry, samples, "48")
    assert len(identify(geometry, samples, "42", prior=True).names) == 42


def test_bad_options_are_refused(geometry: Geometry, corners: np.ndarray) -> None:
    samples = simulate_samples(geometry, corners, 0.01, np.random.default_rng(0))
    with pytest.raises(CalibrationError, match="unknown robust loss"):
        identify(geometry, samples, robust="cauchy")
    with pytest.raises(CalibrationError, match="names no parameter"):
        identify(geometry, samples, "leg7.offset")


def test_residuals_are_pure_and_the_jacobian_is_analytic(geometry: Geometry, corners: np.ndarray) -> None:
    rng = np.random.default_rng(40)
    truth = perturbed_geometry(geometry, 0.5, rng)
    samples = simulate_samples(truth, corners[:20], 0.01, rng)
    model = ParameterModel.build(geometry, "48", prior=True)
    before = parameter_vector(geometry).copy()
    x = model.x0() + rng.normal(0, 0.1, model.size) * model.scales()
    r1 = forward_residual(x, model, samples)
    r2 = forward_residual(x, model, samples)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(parameter_vector(geometry), before)
    jac = forward_jacobian(x, model, samples)
    assert jac.shape == (r1.size, 48)
    numeric = np.empty_like(jac)
    for j in range(48):
        h = 1e-4 * model.scales()[j]
        step = np.zeros(48)
        step[j] = h
        numeric[:, j] = (forward_residual(x + step, model, samples) - forward_residual(x - step, model, samples)) / (2 * h)
    np.testing.assert_allclose(jac, numeric, rtol=1e-4, atol=1e-5 * np.abs(jac).max())


def test_noise_without_covariances_is_estimated_and_sigma_follows_it(geometry: Geometry, corners: np.ndarray) -> None:
    rng = np.random.default_rng(50)
    truth = perturbed_geometry(geometry, 0.5, rng)
    measured = simulate_samples(truth, corners, 0.05, rng)
    bare = SampleSet(measured.readings, measured.poses)
    estimated = identify(geometry, bare, ball_sigma_mm=0.01)
    fixed = identify(geometry, bare, ball_sigma_mm=0.01, noise="fixed")
    known = identify(geometry, measured)
    assert estimated.noise_assumed and not known.noise_assumed
    assert estimated.noise.applied and not known.noise.applied and not fixed.noise.applied
    assert estimated.noise.ball_sigma_mm == pytest.approx(0.05, rel=0.1)
    assert estimated.noise.low < 5.0 < estimated.noise.high and estimated.noise.resolved
    assert estimated.reduced_chi2 == pytest.approx(1.0, rel=0.3)
    assert fixed.reduced_chi2 == pytest.approx(25.0, rel=0.3)  # (0.05 / 0.01)², as stated and not acted on
    assert known.reduced_chi2 == pytest.approx(1.0, rel=0.3) and not known.noise.resolved
    np.testing.assert_allclose(estimated.sigma, known.sigma, rtol=0.2)
    text = summary(estimated)
    assert "estimated from the residuals" in text and "started from 10 µm" in text
    assert "warning: the data put the ball noise at 4." in text and "the given 10 µm" in text
    assert "pose covariances: the residuals put their scale at" in summary(known) and "warning" not in summary(known)
    report = json.loads(json.dumps(to_dict(known)))
    assert report["rank"] == 48 and len(report["sigma"]) == 48 and report["noise"]["resolved"] is False
    assert "leg3.scale" in parameter_table(known) and "ppm" in parameter_table(known)
