"""Trajectories: synchronised moves that respect every axis and leg limit, and refusal of unreachable targets."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.loop.trajectory import MotionLimits, PoseMove, plan_move
from kinematics import LimitError, load_geometry, readings_from_poses
from tests.helpers import DEFAULT_GEOMETRY
from tests.kinematics_strategies import workspace_poses

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
LIMITS = MotionLimits()
DT = 0.002


def assert_within_limits(poses: np.ndarray) -> None:
    """Set-point poses sampled every DT keep the axis rate and the leg rate and acceleration limits."""
    axis_velocity = np.abs(np.diff(poses, axis=0)) / DT
    assert np.all(axis_velocity <= LIMITS.velocity * (1 + 1e-6) + 1e-9)
    readings = readings_from_poses(GEOMETRY, poses)
    leg_velocity = np.abs(np.diff(readings, axis=0)) / DT
    leg_acceleration = np.abs(np.diff(readings, 2, axis=0)) / DT**2
    assert leg_velocity.max(initial=0.0) <= LIMITS.leg_velocity
    assert leg_acceleration.max(initial=0.0) <= LIMITS.leg_acceleration * 1.02  # second differences at the profile's kinks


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
    assert_within_limits(poses)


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


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_huge_finite_angle_is_refused_by_name_without_a_numeric_warning() -> None:
    target = GEOMETRY.home.copy()
    target[3] = 1e307  # rad: beyond what degrees can hold
    with pytest.raises(LimitError, match=r"outside the workspace .*\(roll = inf\); refused"):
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


# --- braking a move in progress (a stall of the readings: bring the set-points to rest on the path) ---------


MOVE = plan_move(GEOMETRY, GEOMETRY.home, GEOMETRY.home + np.array([180.0, -60.0, 120.0, 0.05, -0.08, 0.1]), LIMITS)


def test_the_path_rate_is_the_derivative_of_the_progress() -> None:
    move = MOVE
    assert move.t_cruise > 0  # a trapezoid: ramp, cruise and ramp all sampled
    times = np.linspace(0.0, move.duration, 2001)[1:-1]
    h = 1e-7
    numeric = [(move.progress(t + h) - move.progress(t - h)) / (2 * h) for t in times]
    np.testing.assert_allclose([move.rate(t) for t in times], numeric, rtol=1e-5, atol=1e-6)
    assert move.rate(0.0) == move.rate(move.duration) == move.rate(-1.0) == move.rate(move.duration + 1) == 0.0
    assert max(move.rate(t) for t in times) == pytest.approx(move.v)


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.2, 0.5, 0.8, 0.95, 1.0])
def test_a_brake_continues_the_move_then_decelerates_at_its_acceleration_to_rest(fraction: float) -> None:
    move = MOVE
    t0 = fraction * move.duration
    brake = move.braking(t0)
    s0, rate0 = move.progress(t0), move.rate(t0)
    # continuity of pose and rate at the start of the brake; the same straight path and target
    np.testing.assert_array_equal(brake.pose_at(0.0), move.pose_at(t0))
    assert brake.rate(0.0) == rate0 and brake.s0 == s0
    np.testing.assert_array_equal(brake.target, move.target)
    assert brake.original is move and brake.braking(0.001).original is move
    # the deceleration is the move's path acceleration a, up to the stop
    assert brake.duration == pytest.approx(rate0 / move.a)
    if brake.duration > 0:
        inner = np.linspace(0.0, brake.duration, 41)[1:-1]
        h = brake.duration / 1000
        second = [(brake.progress(t + h) - 2 * brake.progress(t) + brake.progress(t - h)) / h**2 for t in inner]
        np.testing.assert_allclose(second, -move.a, rtol=1e-4)
        first = [(brake.progress(t + h) - brake.progress(t - h)) / (2 * h) for t in inner]
        np.testing.assert_allclose(first, [brake.rate(t) for t in inner], rtol=1e-6, atol=1e-9)
    # at rest from the stop on, at s0 + ṡ0²/(2a), never past the end of the path
    stop = min(1.0, s0 + rate0**2 / (2 * move.a))
    assert brake.s_stop == pytest.approx(stop, abs=1e-12) and brake.s_stop <= 1.0
    for t in (brake.duration, brake.duration + 0.01, brake.duration + 10.0):
        assert brake.rate(t) == 0.0
        np.testing.assert_array_equal(brake.pose_at(t), brake.stop)
    np.testing.assert_allclose(brake.stop, move.start + stop * move.delta, atol=1e-9)
    if fraction == 0.0 or fraction == 1.0:
        assert brake.duration == 0.0  # at rest already: stops where it is
        np.testing.assert_array_equal(brake.stop, move.pose_at(t0))


def test_a_brake_in_the_final_ramp_stops_at_the_target() -> None:
    move = MOVE
    brake = move.braking(move.duration - 0.5 * move.t_ramp)  # the move's own deceleration goes on
    assert brake.s_stop == pytest.approx(1.0, abs=1e-12) and brake.s_stop <= 1.0
    np.testing.assert_allclose(brake.stop, move.target, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(workspace_poses(GEOMETRY), workspace_poses(GEOMETRY), st.floats(0.0, 1.0))
def test_braked_set_points_respect_axis_and_leg_limits(start: np.ndarray, target: np.ndarray, fraction: float) -> None:
    move = plan_move(GEOMETRY, start, target, LIMITS)
    t0 = DT * round(fraction * move.duration / DT)  # braked on a cycle's deadline, as the controller does
    brake = move.braking(t0)
    before = np.array([move.pose_at(t) for t in np.arange(0.0, t0 - DT / 2, DT)])  # the cycles before the brake
    after = np.array([brake.pose_at(t) for t in np.arange(0.0, brake.duration + 3 * DT, DT)])
    poses = np.concatenate([before.reshape(-1, 6), after])
    np.testing.assert_allclose(poses[-1], brake.stop, atol=1e-12)
    assert_within_limits(poses)
