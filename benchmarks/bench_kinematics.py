"""Kinematics figures: FK warm/cold/batch, IK batch, J_G at 200 poses, and FK against scipy.optimize.root."""

from __future__ import annotations

import numpy as np
from scipy.optimize import root

from benchmarks.common import median_seconds
from kinematics import (
    Geometry,
    error_jacobian,
    forward_kinematics,
    forward_kinematics_batch,
    inverse_kinematics,
    load_geometry,
    readings_from_poses,
    rotation_matrix,
    warm_up,
)
from kinematics.geometry import default_geometry_path


def scipy_fk(geometry: Geometry, readings: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """The same FK problem (leg-length residuals, analytic Jacobian in numpy) solved by scipy.optimize.root."""
    target = geometry.offset + (1.0 + geometry.scale) * readings

    def residual(x: np.ndarray) -> np.ndarray:
        legs = geometry.platform @ rotation_matrix(x[3:]).T + x[:3] - geometry.base
        return np.linalg.norm(legs, axis=1) - target

    from kinematics import leg_jacobian

    solution = root(residual, guess, jac=lambda x: leg_jacobian(geometry, x), method="hybr", tol=1e-12)
    return np.asarray(solution.x)


def run() -> dict[str, float]:
    """All kinematics figures, medians over repeats."""
    geometry = load_geometry(default_geometry_path())
    warm_up(geometry)
    rng = np.random.default_rng(0)
    pose = rng.uniform(geometry.workspace_min, geometry.workspace_max)
    readings = readings_from_poses(geometry, pose)[0]
    near = pose + np.r_[1.0, 0.0, 0.0, np.radians(0.1), 0.0, 0.0]
    warm = median_seconds(lambda: forward_kinematics(geometry, readings, near), repeats=9, inner=2000)
    corner = geometry.workspace_max.copy()
    corner_readings = readings_from_poses(geometry, corner)[0]
    cold = median_seconds(lambda: forward_kinematics(geometry, corner_readings, geometry.home), repeats=9, inner=2000)
    scipy = median_seconds(lambda: scipy_fk(geometry, readings, near), repeats=5, inner=100)
    assert np.allclose(scipy_fk(geometry, readings, near), pose, atol=1e-6)
    many = rng.uniform(geometry.workspace_min, geometry.workspace_max, (100_000, 6))
    many_readings = readings_from_poses(geometry, many)
    batch = median_seconds(lambda: forward_kinematics_batch(geometry, many_readings), repeats=5)
    ik = median_seconds(lambda: inverse_kinematics(geometry, many), repeats=5)
    poses200, readings200 = many[:200], many_readings[:200]
    jac = median_seconds(lambda: error_jacobian(geometry, poses200, readings200), repeats=9, inner=20)
    return {
        "fk_warm_us": warm * 1e6,
        "fk_cold_us": cold * 1e6,
        "fk_scipy_root_warm_us": scipy * 1e6,
        "fk_speedup_vs_scipy_root": scipy / warm,
        "fk_batch_poses_per_s": 100_000 / batch,
        "ik_batch_poses_per_s": 100_000 / ik,
        "jacobian_200_ms": jac * 1e3,
    }


BENCHMARKS = {"kinematics": run}
