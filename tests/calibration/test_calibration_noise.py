"""The identification learns the CMM's noise: recovery at the Cramér–Rao floor whatever noise is stated."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from calibration.identify import identify
from calibration.model import model_mask
from calibration.noise import effective_parameters, update
from calibration.poses import random_poses, stroke_margin
from calibration.report import summary
from calibration.samples import SampleSet, write_samples_csv
from calibration.simulate import simulate_samples
from calibration.study.noise_trials import prior_truth, run_noise_trials
from kinematics import Geometry, load_geometry, parameter_sigmas, parameter_vector
from tests.helpers import REPO_ROOT, stewart

PRECISION = REPO_ROOT / "configs" / "precision-100.toml"


@pytest.fixture(scope="module")
def precision() -> Geometry:
    return load_geometry(PRECISION)


@pytest.mark.parametrize("noise_mm", [0.001, 0.01, 0.1])
def test_recovery_reaches_the_floor_whatever_noise_is_stated(precision: Geometry, noise_mm: float) -> None:
    # The oracle (true covariances) is the MAP with the true weights, whose Bayesian mean squared error is the
    # floor; its difference from each statement's error has a tiny variance, so 3 trials measure the ratio.
    rows = run_noise_trials(precision, noise_mm, models=("48",), trials=3, validation=100)
    for row in rows:
        pos, ori = row.paired_ratios()
        assert 0.9 <= pos <= 1.1 and 0.9 <= ori <= 1.1, (row.factor, pos, ori)
        np.testing.assert_allclose(row.estimated_sigma_mm, noise_mm, rtol=0.2)
        # the direct Monte Carlo figure, far noisier at 3 trials, agrees loosely
        assert 0.6 < row.ratios()[0] < 1.5, row.ratios()


def test_calibrate_prints_the_estimated_ball_noise_within_20_percent(precision: Geometry, tmp_path: Path) -> None:
    rng = np.random.default_rng(70)
    truth = prior_truth(precision, rng)
    measured = simulate_samples(truth, random_poses(precision, 120, rng), 0.001, rng)
    write_samples_csv(tmp_path / "samples.csv", SampleSet(measured.readings, measured.poses))
    result = stewart("calibrate", "samples.csv", "--geometry", str(PRECISION), "--ball-sigma", "0.01",
                     "--folds", "0", "-o", "cal.toml", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    found = re.search(r"ball noise ([\d.]+) µm estimated from the residuals \(([\d.]+) µm – ([\d.]+) µm", result.stdout)
    assert found, result.stdout
    estimate, low, high = (float(v) / 1000 for v in found.groups())
    assert estimate == pytest.approx(0.001, rel=0.2) and low < 0.001 < high
    assert "warning: the data put the ball noise at" in result.stdout  # 10 µm was stated


def test_few_samples_leave_the_scale_uncertain_not_overfitted(precision: Geometry) -> None:
    rng = np.random.default_rng(71)
    truth = prior_truth(precision, rng, "42")
    measured = simulate_samples(truth, random_poses(precision, 9, rng), 0.002, rng)
    result = identify(precision, SampleSet(measured.readings, measured.poses), "42", prior=False)
    noise = result.noise
    assert noise.dof == pytest.approx(54 - 42) and noise.determined == pytest.approx(42)
    assert noise.high / noise.low > 2.0  # 12 dof: a wide interval, reported as such
    assert "12 dof" in summary(result)
    assert "warning" not in summary(result)  # the default start is not a statement to warn about


def test_the_scale_update_is_the_evidence_fixed_point() -> None:
    # without a prior on s, ln s² = ln(χ²₀/ν) exactly; the weak prior moves it only when ν is small
    stats = update(chi2=700.0, rows=720.0, determined=48.0, log_variance=np.log(4.0))
    assert np.exp(stats.log_variance) == pytest.approx(4.0 * 700.0 / 672.0, rel=2e-3)
    small = update(chi2=40.0, rows=10.0, determined=8.0, log_variance=0.0)
    assert 0.0 < small.log_variance < np.log(20.0)  # pulled from χ²/ν = 20 toward the stated scale
    noiseless = update(0.0, 720.0, 48.0, 0.0)  # data that fit exactly: the scale stops at its limit
    assert noiseless.dof == 672.0 and np.exp(noiseless.log_variance / 2) == pytest.approx(1e-4)
    jac = np.eye(3) * np.array([100.0, 1.0, 0.01])
    assert effective_parameters(jac, np.ones(3)) == pytest.approx(1 / (1 + 1e-4) + 0.5 + 1e-4 / (1 + 1e-4))
    assert effective_parameters(jac, None) == 3


def test_margins_follow_the_stroke(precision: Geometry) -> None:
    assert stroke_margin(precision) == pytest.approx(36.0 / 118.0)
    assert stroke_margin(precision, 2.0) == 2.0
    assert parameter_sigmas(precision)[0] == 0.03


def test_exact_samples_without_covariance_stop_the_scale_at_its_limit(precision: Geometry) -> None:
    rng = np.random.default_rng(72)
    truth = prior_truth(precision, rng, "42")
    exact = simulate_samples(truth, random_poses(precision, 30, rng), 0.0, rng)
    result = identify(precision, SampleSet(exact.readings, exact.poses), "42")
    assert result.noise.at_limit and "limit of the scale" in summary(result)
    # 1 nm of noise against a 30 µm prior: the prior still holds the weakest combinations by a few 1e-7 mm
    np.testing.assert_allclose(result.estimates, parameter_vector(truth)[model_mask("42")], atol=1e-5)
