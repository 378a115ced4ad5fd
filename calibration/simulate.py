"""Simulated calibration data: a perturbed "true" geometry and CMM-measured samples from it.

Noise is applied where a CMM applies it: on each tooling-ball coordinate (isotropic Gaussian, σ in mm);
the pose is then fitted to the balls (`frames.fit_poses`), which also gives its covariance.
Leg readings are exact unless `reading_sigma_mm` is given. Used by tests, benchmarks and the study.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from calibration.errors import CalibrationError
from calibration.frames import fit_poses, pose_covariances
from calibration.model import ModelSpec, model_mask, parameter_units
from calibration.samples import SampleSet
from kinematics import Geometry, geometry_from_vector, inverse_kinematics, parameter_vector, transform_points


def perturbed_geometry(nominal: Geometry, sigma_mm: float, rng: np.random.Generator, model: ModelSpec = "48",
                       name: str = "truth") -> Geometry:
    """A "true" geometry: the chosen parameters moved by N(0, σ²) in mm-equivalents (scales σ / stroke span)."""
    mask = model_mask(model)
    deviation = rng.normal(0.0, sigma_mm, mask.size) / parameter_units(nominal)
    return geometry_from_vector(nominal, parameter_vector(nominal) + np.where(mask, deviation, 0.0), name)


def measured_balls(truth: Geometry, poses: ArrayLike, ball_sigma_mm: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Tooling-ball centres (N, M, 3) in the base frame (mm) at the true poses, with CMM noise σ (mm)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    balls = np.stack([transform_points(pose, truth.balls_platform) for pose in p])
    if ball_sigma_mm > 0:
        balls = balls + rng.normal(0.0, ball_sigma_mm, balls.shape)
    return balls


def simulate_samples(truth: Geometry, poses: ArrayLike, ball_sigma_mm: float, rng: np.random.Generator,
                     reading_sigma_mm: float = 0.0, keep_balls: bool = False) -> SampleSet:
    """Samples at the true poses (mm, rad): exact IK readings (+ optional noise) and ball-fitted measured poses.

    With ball_sigma_mm = 0 the poses are exact and the covariance is that of 1 µm ball noise (a weight only).
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    ik = inverse_kinematics(truth, p)
    if not ik.within_stroke.all():
        bad = int(np.flatnonzero(~ik.within_stroke.all(axis=1))[0])
        raise CalibrationError(f"pose {bad} is outside the true geometry's stroke. Fix: generate poses with a "
                               "stroke margin (calibration.poses)")
    readings = ik.readings
    if reading_sigma_mm > 0:
        readings = readings + rng.normal(0.0, reading_sigma_mm, readings.shape)
    if ball_sigma_mm > 0:
        balls = measured_balls(truth, p, ball_sigma_mm, rng)
        fits = fit_poses(truth.balls_platform, balls, ball_sigma_mm)
        return SampleSet(readings, fits.poses, fits.covariances, balls if keep_balls else None)
    covariances = pose_covariances(truth.balls_platform, p, 1e-3)
    exact = measured_balls(truth, p, 0.0, rng) if keep_balls else None
    return SampleSet(readings, p, covariances, exact)
