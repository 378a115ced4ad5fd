"""Trajectories: synchronised moves that respect every axis and leg limit, and refusal of unreachable targets."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.trajectory import MotionLimits, PoseMove, plan_move
from kinematics import LimitError, load_geometry, readings_from_poses
from tests.helpers import DEFAULT_GEOMETRY
from tests.kinematics_strategies import workspace_poses

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
LIMITS = MotionLimits()
DT = 0.002


def sampled(move: PoseMove, dt: float = DT) -> np.ndarray:
    times = np.arange(0.0, move.duration + 2 * dt, dt)
    return np.array([move.pose_at(t) for t in times])


@settings(max_examples=60, deadline=None)
@given(workspace_poses(GEOMETRY), workspace_poses(GEOMETRY))
def test_moves_respect_axis_and_leg_limits_and_arrive(start: np.ndarray, target: np.ndarray) -> None:
    move = plan_move(GEOMETRY, start, target, LIMITS)
    poses = sampled(move)
    np.testing.assert_allclose(poses[0], start, atol=1e-12)
    np.testing.assert_allclose(poses[-1], target, atol=1e-12)
    axis_velocity = np.abs(np.diff(poses, axis=0)) / DT
    assert np.all(axis_velocity <= LIMITS.velocity * (1 + 1e-6) + 1e-9)
    readings = readings_from_poses(GEOMETRY, poses)
    leg_velocity = np.abs(np.diff(readings, axis=0)) / DT
    leg_acceleration = np.abs(np.diff(readings, 2, axis=0)) / DT**2
    assert leg_velocity.max(initial=0.0) <= LIMITS.leg_velocity
    assert leg_acceleration.max(initial=0.0) <= LIMITS.leg_acceleration * 1.02  # second differences at the profile's kinks


def test_all_axes_start_and_stop_together() -> None:
    start = GEOMETRY.home
    target = start + np.array([150.0, -20.0, 5.0, 0.0, 0.1, 0.0])
    move = plan_move(GEOMETRY, start, target, LIMITS)
    halfway = move.pose_at(move.duration / 2) - start
    np.testing.assert_allclose(halfway / (target - start + 1e-300), np.where(target != start, 0.5, 0.0), atol=1e-9)


@given(st.sampled_from([0, 1, 2, 3, 4, 5]), st.sampled_from([-1.0, 1.0]))
def test_targets_outside_the_workspace_are_refused_by_name(axis: int, sign: float) -> None:
    target = GEOMETRY.home.copy()
    target[axis] = (GEOMETRY.workspace_max if sign > 0 else GEOMETRY.workspace_min)[axis] + sign * 1e-3
    with pytest.raises(LimitError, match=r"outside the workspace .*refused, nothing sent"):
        plan_move(GEOMETRY, GEOMETRY.home, target, LIMITS)


def test_non_finite_target_is_refused() -> None:
    with pytest.raises(LimitError, match="not finite"):
        plan_move(GEOMETRY, GEOMETRY.home, np.full(6, np.nan), LIMITS)


def test_path_through_the_stroke_end_is_refused() -> None:
    corners = np.array([np.where(np.array(bits, bool), GEOMETRY.workspace_max, GEOMETRY.workspace_min)
                        for bits in itertools.product((0, 1), repeat=6)])
    closest = corners[np.argmin(readings_from_poses(GEOMETRY, corners).min(axis=1))]  # 50.7 mm from the end stop
    plan_move(GEOMETRY, GEOMETRY.home, closest, LIMITS)  # reachable with the default 2 mm margin
    with pytest.raises(LimitError, match=r"takes leg \d to .* outside its stroke"):
        plan_move(GEOMETRY, GEOMETRY.home, closest, MotionLimits(stroke_margin=60.0))


def test_a_vanishing_move_is_finite_and_short() -> None:
    move = plan_move(GEOMETRY, GEOMETRY.home, GEOMETRY.home + np.array([1e-300, 0, 0, 0, 0, 1e-200]), LIMITS)
    assert 0.0 < move.duration < 0.01
    assert np.all(np.isfinite(sampled(move)))
