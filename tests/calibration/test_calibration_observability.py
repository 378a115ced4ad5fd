"""Observability figures: scaling laws of the noise amplification index, condition and log det."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.observability import index_from_eigenvalues, pose_set_figures
from calibration.poses import factorial_poses, random_poses
from kinematics import Geometry, default_geometry_path, load_geometry


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_repeating_a_pose_set_scales_the_figures_as_the_definitions_say(geometry: Geometry) -> None:
    poses = random_poses(geometry, 40, np.random.default_rng(1))
    once = pose_set_figures(geometry, poses)
    twice = pose_set_figures(geometry, np.concatenate([poses, poses]))
    # singular values grow by √2: O = σ_p²/σ_1 by √2, the condition stays, log det grows by n·ln 2
    assert twice.nai == pytest.approx(math.sqrt(2) * once.nai, rel=1e-9)
    assert twice.condition == pytest.approx(once.condition, rel=1e-9)
    assert twice.log_det == pytest.approx(once.log_det + 48 * math.log(2), rel=1e-9)
    assert once.size == 40 and once.singular_values.shape == (48,)
    assert once.nai == pytest.approx(once.singular_values[-1] ** 2 / once.singular_values[0])


def test_corners_observe_better_than_random_poses_and_a_smaller_model_is_better_conditioned(geometry: Geometry) -> None:
    corners = pose_set_figures(geometry, factorial_poses(geometry))
    rand = pose_set_figures(geometry, random_poses(geometry, 64, np.random.default_rng(2)))
    assert corners.nai > rand.nai and corners.log_det > rand.log_det
    assert pose_set_figures(geometry, factorial_poses(geometry), "42").condition < corners.condition
    assert "noise amplification index" in corners.describe()


def test_index_from_eigenvalues() -> None:
    lam = np.array([[1.0, 4.0, 16.0]])
    assert index_from_eigenvalues(lam, "nai")[0] == pytest.approx(1.0 / 4.0)
    assert index_from_eigenvalues(lam, "dopt")[0] == pytest.approx(math.log(64.0))
    assert index_from_eigenvalues(lam, "condition")[0] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="unknown index"):
        index_from_eigenvalues(lam, "e-optimal")
