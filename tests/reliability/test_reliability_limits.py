"""Reliability, limits under random commands: zero set-points outside the stroke, leg rates within limits.

Targets are drawn by hypothesis, reachable and unreachable (up to a quarter of the workspace span beyond it on
every axis, plus non-finite values). Two levels:
- the planner and the per-cycle guard: every accepted move, sampled on the 500 Hz deadline grid through the
  same compiled IK the controller uses, stays inside the stroke and within the leg velocity and acceleration
  limits; every refused target is refused for a reason that holds (fast profile here; 10^5 targets in
  benchmarks/bench_reliability.py, group `limits`);
- the real controller on the virtual rig, commanded while holding and while moving: the set-points it logged
  (/legs/setpoints), differenced, obey the same limits.
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from hil.log import format as fmt
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig, ControllerError, State
from hil.loop.trajectory import MotionLimits, PoseMove, check_target, plan_move
from hil.session import Endpoints, open_hardware
from kinematics import Geometry, LimitError, inverse_kinematics, load_geometry, readings_for_pose
from tests.helpers import DEFAULT_GEOMETRY
from tests.reliability.test_reliability_faults import log_messages
from tests.transports import VirtualRig

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
LIMITS = MotionLimits()
PERIOD_NS = 2_000_000  # 500 Hz
SPAN = GEOMETRY.workspace_max - GEOMETRY.workspace_min


def target_strategy(geometry: Geometry = GEOMETRY) -> st.SearchStrategy[NDArray[np.float64]]:
    """Poses (mm, rad) within the workspace widened by a quarter of its span, some on its faces, a few non-finite."""
    span = geometry.workspace_max - geometry.workspace_min
    axes = []
    for k in range(6):
        lo, hi = float(geometry.workspace_min[k]), float(geometry.workspace_max[k])
        axes.append(st.one_of(
            st.floats(lo - 0.25 * span[k], hi + 0.25 * span[k]),
            st.sampled_from([lo, hi, float(geometry.home[k])]),
            st.floats(lo, hi),
        ))
    finite = st.tuples(*axes).map(lambda values: np.array(values, dtype=np.float64))
    wild = st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 6).map(np.array)
    return st.one_of(finite, finite, finite, finite, finite, finite, finite, finite, finite, wild)


def setpoint_rates(t_ns: NDArray[np.int64], setpoints: NDArray[np.float64],
                   geometry: Geometry = GEOMETRY) -> dict[str, float]:
    """Worst leg velocity (mm/s) and acceleration (mm/s²) by differencing set-points, and the count outside stroke."""
    setpoints = np.asarray(setpoints, dtype=np.float64).reshape(-1, 6)
    outside = int(np.count_nonzero((setpoints < geometry.stroke[:, 0]) | (setpoints > geometry.stroke[:, 1])))
    if len(setpoints) < 3:
        return {"velocity": 0.0, "acceleration": 0.0, "outside": float(outside)}
    dt = np.diff(t_ns) / 1e9
    velocity = np.diff(setpoints, axis=0) / dt[:, None]
    acceleration = np.diff(velocity, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    return {"velocity": float(np.abs(velocity).max()), "acceleration": float(np.abs(acceleration).max()),
            "outside": float(outside)}


def sampled_setpoints(move: PoseMove, geometry: Geometry = GEOMETRY) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The set-points the controller's per-cycle guard computes for a move, one per 500 Hz deadline."""
    cycles = math.ceil(move.duration * 1e9 / PERIOD_NS) + 2
    t_ns = np.arange(cycles, dtype=np.int64) * PERIOD_NS
    out = np.empty((cycles, 6))
    for i, t in enumerate(t_ns):
        out[i], inside = readings_for_pose(geometry, move.pose_at(t / 1e9))
        assert inside, f"set-point outside the stroke at {t / 1e9:.3f} s of the move to {move.target.tolist()}"
    return t_ns, out


def refusal_is_justified(start: NDArray[np.float64], target: NDArray[np.float64], limits: MotionLimits = LIMITS,
                         geometry: Geometry = GEOMETRY) -> bool:
    """True when the target is outside the workspace or the straight path leaves the stroke (with margin)."""
    try:
        check_target(geometry, target)
    except LimitError:
        return True
    s = np.linspace(0.0, 1.0, 65)
    readings = inverse_kinematics(geometry, start + s[:, None] * (target - start)).readings
    lo = geometry.stroke[:, 0] + limits.stroke_margin
    hi = geometry.stroke[:, 1] - limits.stroke_margin
    return bool(np.any((readings < lo) | (readings > hi)))


def check_one_target(start: NDArray[np.float64], target: NDArray[np.float64]) -> dict[str, float] | None:
    """Plan start -> target; None if refused (justly), else the worst rates of its sampled set-points."""
    try:
        move = plan_move(GEOMETRY, start, target, LIMITS)
    except LimitError:
        assert refusal_is_justified(start, target), f"reachable target refused: {target.tolist()}"
        return None
    t_ns, setpoints = sampled_setpoints(move)
    return setpoint_rates(t_ns, setpoints)


def reachable_start(values: NDArray[np.float64]) -> bool:
    """A start pose the platform can be at: inside the workspace and the stroke (with margin)."""
    return not refusal_is_justified(GEOMETRY.home, values) if np.all(np.isfinite(values)) else False


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(start=target_strategy().filter(reachable_start), target=target_strategy())
def test_planned_moves_stay_in_stroke_and_within_leg_rates(start: NDArray[np.float64],
                                                           target: NDArray[np.float64]) -> None:
    rates = check_one_target(start, target)
    if rates is not None:
        assert rates["outside"] == 0
        assert rates["velocity"] <= LIMITS.leg_velocity * (1 + 1e-9)
        assert rates["acceleration"] <= LIMITS.leg_acceleration * (1 + 1e-9)


# --- the real controller -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig() -> Any:
    """The simulator in this process on a virtual bus."""
    r = VirtualRig(channel="rel-limits")
    try:
        yield r
    finally:
        r.close()


def drive_targets(rig: VirtualRig, commands: Sequence[tuple[NDArray[np.float64], float]],
                  config: ControllerConfig | None = None) -> tuple[dict[str, float], dict[str, int]]:
    """Command each target after `delay` s (0: once settled), then check the logged set-points."""
    rig.call("clear_faults")
    buffer = io.BytesIO()
    counts = {"accepted": 0, "refused": 0, "busy": 0}
    with open_hardware(Endpoints.from_json(rig.endpoints)) as (_bus, legs, _cmm):
        legs.reset_faults()
        with LogWriter(buffer) as log, Controller(legs, GEOMETRY, log, config or ControllerConfig()) as controller:
            controller.enable()
            time.sleep(0.05)
            for target, delay in commands:
                if delay:
                    time.sleep(delay)
                elif controller.state != State.ENABLED:
                    controller.wait_settled(10.0)
                try:
                    controller.move_to(target)
                    counts["accepted"] += 1
                except LimitError:
                    counts["refused"] += 1
                except ControllerError:
                    counts["busy"] += 1  # refused while a move is under way
                assert controller.state != State.FAULT, controller.fault_reason
            if controller.state != State.ENABLED:
                controller.wait_settled(10.0)
            controller.disable()
    messages = log_messages(buffer, fmt.TOPIC_SETPOINTS)
    t_ns = np.array([m["t_ns"] for m in messages], dtype=np.int64)
    setpoints = np.array([m["setpoints_mm"] for m in messages])
    return commanded_rates(t_ns, setpoints), counts


def commanded_rates(t_ns: NDArray[np.int64], setpoints: NDArray[np.float64]) -> dict[str, float]:
    """`setpoint_rates` of what the controller commanded: across a stall of the host (no set-point for
    `stall_periods` periods or more) the drives held and nothing was commanded, so the runs on either side
    are differenced on their own. After a stall the held set-point is sent until the move is re-planned
    from rest at the measured pose (hil.loop.cycle): where a drive's watchdog held it short of that set-point,
    the first re-planned one is where the leg is, not a step of the command. Each run after a stall is
    differenced from its first re-planned set-point on."""
    gap_ns = ControllerConfig().stall_periods * PERIOD_NS
    cuts = np.flatnonzero(np.diff(t_ns) >= gap_ns) + 1
    worst = {"velocity": 0.0, "acceleration": 0.0, "outside": 0.0}
    for k, (times, values) in enumerate(zip(np.split(t_ns, cuts), np.split(setpoints.reshape(-1, 6), cuts),
                                            strict=True)):
        worst["outside"] += float(np.count_nonzero((values < GEOMETRY.stroke[:, 0]) | (values > GEOMETRY.stroke[:, 1])))
        if k:  # after a stall: from the first set-point that is not the held one
            moved = np.flatnonzero(np.abs(values - values[0]).max(axis=1) > 0)
            start = int(moved[0]) if len(moved) else len(values)
            times, values = times[start:], values[start:]
        rates = setpoint_rates(times, values)
        worst = {key: max(worst[key], rates[key]) if key != "outside" else worst[key] for key in worst}
    return worst


@settings(max_examples=3, deadline=None, phases=[Phase.explicit, Phase.generate], database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                HealthCheck.too_slow])
@given(commands=st.lists(st.tuples(target_strategy(), st.sampled_from([0.0, 0.0, 0.05, 0.15])),
                         min_size=6, max_size=6))
def test_random_targets_through_the_controller_keep_the_logged_setpoints_within_limits(
        rig: VirtualRig, commands: list[tuple[NDArray[np.float64], float]]) -> None:
    rates, counts = drive_targets(rig, commands)
    assert rates["outside"] == 0
    assert rates["velocity"] <= LIMITS.leg_velocity, rates
    assert rates["acceleration"] <= LIMITS.leg_acceleration, rates
    assert sum(counts.values()) == len(commands)


def test_a_new_target_while_moving_is_refused_and_nothing_jumps(rig: VirtualRig) -> None:
    far = GEOMETRY.home + np.array([150.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    back = GEOMETRY.home + np.array([-150.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    rates, counts = drive_targets(rig, [(far, 0.0), (back, 0.1)])
    assert counts == {"accepted": 1, "refused": 0, "busy": 1}
    assert rates["acceleration"] <= LIMITS.leg_acceleration, rates
