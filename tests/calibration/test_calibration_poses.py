"""Pose generators: corners, random and coordinate exchange, always inside the stroke."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.observability import pose_set_figures
from calibration.poses import (
    coordinate_exchange,
    factorial_poses,
    generate_poses,
    random_poses,
    within_stroke,
)
from kinematics import Geometry, default_geometry_path, load_geometry


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_factorial_gives_the_64_corners(geometry: Geometry) -> None:
    poses = factorial_poses(geometry)
    assert poses.shape == (64, 6) and len(np.unique(poses, axis=0)) == 64
    at_limits = np.isclose(poses, geometry.workspace_min) | np.isclose(poses, geometry.workspace_max)
    assert at_limits.all() and within_stroke(geometry, poses).all()


def test_corners_outside_the_stroke_are_pulled_toward_home(geometry: Geometry) -> None:
    short = replace(geometry, stroke=geometry.stroke * np.array([1.0, 0.85]) + np.array([120.0, 0.0]))
    corners = np.where(np.isclose(factorial_poses(geometry), geometry.workspace_min),
                       geometry.workspace_min, geometry.workspace_max)
    assert not within_stroke(short, corners).all()
    poses = factorial_poses(short)
    assert within_stroke(short, poses).all()
    moved = ~np.all(np.isclose(poses, corners), axis=1)
    assert moved.any()
    fractions = (poses[moved] - short.home) / (corners[moved] - short.home)
    assert np.allclose(fractions, fractions[:, :1]) and np.all((fractions > 0.2) & (fractions < 1))


def test_random_poses_are_seeded_inside_box_and_stroke(geometry: Geometry) -> None:
    a = random_poses(geometry, 50, np.random.default_rng(3))
    b = random_poses(geometry, 50, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert np.all((a >= geometry.workspace_min) & (a <= geometry.workspace_max))
    assert within_stroke(geometry, a, margin_mm=10.0).all()


def test_coordinate_exchange_improves_the_index_every_pass(geometry: Geometry) -> None:
    rng = np.random.default_rng(4)
    start = random_poses(geometry, 16, rng)
    result = coordinate_exchange(geometry, 16, rng, start=start, max_passes=3, levels=5)
    assert np.all(np.diff(result.history) >= -1e-12 * result.history[0])
    assert result.history[-1] > 3 * result.history[0]
    assert within_stroke(geometry, result.poses).all()
    assert pose_set_figures(geometry, result.poses).nai == pytest.approx(result.history[-1], rel=1e-6)
    dopt = coordinate_exchange(geometry, 16, rng, index="dopt", start=start, max_passes=2, levels=5)
    assert pose_set_figures(geometry, dopt.poses).log_det > pose_set_figures(geometry, start).log_det


def test_bad_requests_get_clear_errors(geometry: Geometry) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(CalibrationError, match="always gives the 64 corners"):
        generate_poses("factorial", geometry, 100, rng)
    with pytest.raises(CalibrationError, match="unknown method"):
        generate_poses("sobol", geometry, 10, rng)
    with pytest.raises(CalibrationError, match="cannot identify 48"):
        coordinate_exchange(geometry, 5, rng)
    with pytest.raises(CalibrationError, match="unknown index"):
        coordinate_exchange(geometry, 10, rng, index="a-opt")
