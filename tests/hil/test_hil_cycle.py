"""The cycle, one at a time on a clock the test advances: planned ends, stale readings, host stalls, braking."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.canopen.legs import LegNetwork
from hil.loop.controller import ControllerConfig, State
from hil.loop.cycle import CycleController
from hil.session import Endpoints, open_hardware
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY
from tests.transports import VirtualRig

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
PERIOD_NS = ControllerConfig().period_ns
STALL_NS = round(ControllerConfig().stall_periods * PERIOD_NS)  # the shortest gap that is a host stall
ALL_LEGS = {1, 2, 3, 4, 5, 6}


class Stepper:
    """Runs `CycleController.update` one cycle at a time on a clock the test advances (ns).

    The clock never runs ahead of the wall clock: the simulated legs move in real time, and a cycle run before
    its deadline would command set-points that no leg could have followed yet. That tracking error would be the
    test's, not the controller's (it tripped the 40 mm bound on a quiet machine, where cycles ran fastest)."""

    def __init__(self, core: CycleController, legs: LegNetwork) -> None:
        self.core, self.legs = core, legs
        self.now_ns = time.monotonic_ns()
        self.silent: set[int] = set()  # legs (1-based) that are not expected to answer a SYNC
        self.syncs = 0  # SYNCs sent (one a cycle)
        self.setpoints: list[tuple[int, np.ndarray]] = []  # (cycle time, set-points) of every set-point sent

        def recording(send: Any) -> Any:  # records the set-points it sends (send_cycle: with the cycle's SYNC)
            def record(values: Any = None, *args: Any, **kwargs: Any) -> Any:
                self.setpoints += [] if values is None else [(self.now_ns, np.array(values, dtype=np.float64))]
                return send(values, *args, **kwargs)
            return record

        legs.send_setpoints, legs.send_cycle = recording(legs.send_setpoints), recording(legs.send_cycle)  # type: ignore[method-assign]

    def answers_arrived(self, timeout_s: float = 2.0) -> bool:
        """Wait until every leg that should answer the last SYNC has answered (an event, not a pause)."""
        since, expected = self.core.last_sync_ns, [leg - 1 for leg in ALL_LEGS - self.silent]
        deadline = time.monotonic() + timeout_s
        while since and not all(self.legs.latest_readings().timestamps_ns[expected] >= since):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.0002)
        return True

    def step(self, cycles: int = 1, gap_ns: int = 0) -> None:
        """`cycles` cycles; the first comes `gap_ns` late (a stall of the host: the loop did not run)."""
        for k in range(cycles):
            assert self.answers_arrived(), "the simulator did not answer the SYNC"
            self.now_ns += PERIOD_NS + (gap_ns if k == 0 else 0)
            if (early_ns := self.now_ns - time.monotonic_ns()) > 0:
                time.sleep(early_ns / 1e9)
            self.core.update(self.now_ns)
            self.syncs += 1

    def until(self, state: State, most: int = 5000) -> None:
        """Step until `state` (at most `most` cycles)."""
        for _ in range(most):
            if self.core.state == state:
                return
            self.step()
        raise AssertionError(f"not {state.value} after {most} cycles: {self.core.state.value} "
                             f"({self.core.fault_reason})")

    def silence(self, rig: VirtualRig, legs: set[int], on: bool = True) -> None:
        """Encoders of `legs` stop answering SYNC from the next SYNC on; or resume, with one cycle that takes
        the readings of the last SYNC they did not answer."""
        assert self.answers_arrived()
        deadline = time.monotonic() + 2.0  # the simulator has seen every SYNC sent so far (an event, not a pause)
        while rig.sim.nodes.sync_count < self.syncs and time.monotonic() < deadline:
            time.sleep(0.0002)
        for leg in legs:
            rig.call("drop_encoder", leg, on)
        if on:
            self.silent = self.silent | legs
        else:
            self.step()
            self.silent = self.silent - legs


@pytest.fixture
def cycle_rig() -> Iterator[tuple[VirtualRig, LegNetwork]]:
    """The in-process simulator (virtual bus) and a leg network on it."""
    rig = VirtualRig(channel="cycle-by-cycle")
    try:
        with open_hardware(Endpoints.from_json(rig.endpoints)) as (_bus, legs, _cmm):
            legs.reset_faults()
            yield rig, legs
    finally:
        rig.close()


def enabled(legs: LegNetwork, config: ControllerConfig | None = None, log: Any = None) -> Stepper:
    """A CycleController (default thresholds unless `config`) stepped to ENABLED at the measured pose."""
    core = CycleController(legs, GEOMETRY, log, config or ControllerConfig())
    core.prepare()
    stepper = Stepper(core, legs)
    legs.sync_and_wait(1.0)  # readings to enable at, before the cycle takes the heartbeat (steps wait for none)
    stepper.syncs += 1
    legs.enable()
    stepper.step(3)  # IDLE: SYNC, readings, FK
    assert core.state == State.IDLE and core.measured_pose is not None
    core.take_over()
    assert core.state == State.ENABLED
    return stepper


def test_cycle_by_cycle_a_move_ends_on_its_planned_cycle(cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    stepper = enabled(cycle_rig[1])
    core = stepper.core
    target = GEOMETRY.home + np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.01])
    move = core.move_to(target)
    cycles = int(np.ceil(move.duration * 1e9 / PERIOD_NS))  # the move starts on the next cycle's deadline
    stepper.step(cycles)
    assert core.state == State.MOVING  # one cycle short of the end of the profile, on the test's clock
    stepper.step()
    assert core.state == State.HOLDING
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)
    before = len(stepper.setpoints)
    stepper.step(5)
    assert len(stepper.setpoints) - before == 5  # one set-point per cycle, holding the target
    for _ in range(3000):  # the plant follows in real time; the controller waits for it cycle by cycle
        if (since := core.settled_since_ns()) is not None and stepper.now_ns - since >= 50_000_000:
            break
        stepper.step()
    measured = core.measured_pose
    assert core.settled_since_ns() is not None and measured is not None
    np.testing.assert_allclose(measured[:3], target[:3], atol=0.01)


@pytest.mark.parametrize("part", ["update", "cycle_done"])
def test_cycle_by_cycle_a_bug_in_the_cycle_or_in_its_report_is_a_controlled_stop_not_an_exception(
        cycle_rig: tuple[VirtualRig, LegNetwork], part: str) -> None:
    stepper = enabled(cycle_rig[1])
    core = stepper.core
    stepper.step(3)

    def bug(*args: Any) -> None:
        raise RuntimeError("injected: recorder bug")

    setattr(core.recorder, "setpoints" if part == "update" else "cycle", bug)
    stepper.step()
    core.cycle_done(stepper.now_ns, 0, 0, 0, False)  # raises nothing: the loop thread would have ended
    stepper.until(State.FAULT)
    assert "exception in the control cycle: RuntimeError('injected: recorder bug')" in core.fault_reason
    sent = len(stepper.setpoints)
    for _ in range(3):
        stepper.step()
        core.cycle_done(stepper.now_ns, 0, 0, 0, False)
    assert core.state == State.FAULT and len(stepper.setpoints) == sent  # latched, and still cycling
    cycle_rig[0].call("clear_faults")


def test_cycle_by_cycle_a_silent_encoder_stops_on_the_kth_stale_cycle(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    stepper.step(5)
    stepper.silence(rig, {3})
    stepper.step()  # takes the last full set of readings; its SYNC goes unanswered by leg 3
    k = core.config.stale_cycles
    stepper.step(k - 1)
    assert core.state == State.ENABLED and core.supervisor.stale_in_a_row == k - 1
    sent = len(stepper.setpoints)
    stepper.step()  # the k-th cycle in a row without leg 3
    assert core.state == State.FAULT and f"stale encoder data for {k} cycles" in core.fault_reason
    assert "leg 3" in core.fault_reason and not core.host_fault
    stepper.step(3)
    assert len(stepper.setpoints) == sent  # latched: nothing after the stop
    rig.call("clear_faults")


def test_cycle_by_cycle_a_host_stall_mid_move_is_ridden_through_and_the_move_resumes_bumplessly(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    target = GEOMETRY.home + np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    core.move_to(target)
    stepper.step(40)
    assert core.state == State.MOVING
    held = stepper.setpoints[-1][1]
    stepper.silence(rig, ALL_LEGS)  # the whole machine paused: the simulator does not answer either
    stepper.step(gap_ns=100_000_000)  # the loop wakes 100 ms late
    stepper.silence(rig, ALL_LEGS, on=False)  # its cycle: all six late right after the loop was: the host's
    assert core.state == State.MOVING and core.supervisor.stale_in_a_row == 0
    assert core.supervisor.host_stale_cycles == 1 and core.stalls == 1
    first = len(stepper.setpoints)
    stepper.until(State.HOLDING)
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)
    times = np.array([t for t, _ in stepper.setpoints])
    sent = np.array([v for _, v in stepper.setpoints])
    resumed = first + next(k for k, v in enumerate(sent[first:]) if np.abs(v - held).max() > 0)
    assert np.abs(sent[first - 2:resumed] - held).max() == 0  # the drives kept the set-point they held
    assert np.abs(sent[resumed] - held).max() <= core.config.settle_error_mm + 1e-6  # no jump on resuming
    steps = np.abs(np.diff(sent, axis=0)).max(axis=1) / (np.diff(times) / 1e9)
    assert steps.max() <= core.config.limits.leg_velocity * 1.05  # within the leg rate limit throughout
    assert core.stats.stalls == 1 and core.stats.longest_stall_ns >= 100_000_000


def test_cycle_by_cycle_one_silent_encoder_right_after_a_stall_is_still_a_device_fault(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    stepper.step(5)
    stepper.silence(rig, {4})
    stepper.step(gap_ns=50_000_000)  # a stall, and encoder 4 falls silent at the same time
    stepper.step(core.config.stale_cycles)  # the other five answer: leg 4 is that encoder, not the host
    assert core.state == State.FAULT and "stale encoder data" in core.fault_reason and "leg 4" in core.fault_reason
    assert core.supervisor.host_stale_cycles == 0 and not core.host_fault
    rig.call("clear_faults")


def test_cycle_by_cycle_six_silent_encoders_while_on_time_are_held_through_then_a_device_fault(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    stepper.step(30)  # well past any recovery window
    stepper.silence(rig, ALL_LEGS)  # a stall of the link (the simulator's process, the adapter): all six at once
    stepper.step(20)
    stepper.silence(rig, ALL_LEGS, on=False)
    stepper.step(3)
    assert core.state == State.ENABLED and core.stalls == 1  # ridden through, counted as a stall
    limit = round(core.config.all_stale_timeout_s * core.config.rate_hz)
    stepper.silence(rig, ALL_LEGS)  # silent for good: the bus or the encoders' supply
    stepper.step(limit)
    assert core.state == State.ENABLED
    stepper.step()
    assert core.state == State.FAULT and "stale encoder data from all six encoders" in core.fault_reason
    assert not core.host_fault
    rig.call("clear_faults")


def test_cycle_by_cycle_more_stalls_than_the_budget_stop_and_say_what_to_try(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    stepper = enabled(cycle_rig[1], ControllerConfig(max_stalls_per_min=2))
    core = stepper.core
    for _ in range(2):
        stepper.step(gap_ns=STALL_NS)
        stepper.step(20)
    assert core.state == State.ENABLED and core.stalls == 2  # within the budget: ridden through
    stepper.step(gap_ns=STALL_NS)
    assert core.state == State.FAULT and core.host_fault
    assert "3 stalls of the control loop in the last minute (budget 2" in core.fault_reason
    assert "--rate" in core.fault_reason and "--realtime" in core.fault_reason


def test_cycle_by_cycle_stalls_that_take_more_than_their_share_of_a_minute_stop_and_say_what_to_try(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    stepper = enabled(cycle_rig[1], ControllerConfig(max_stalled_fraction=0.005))  # 0.3 s of the last minute
    core = stepper.core
    for _ in range(3):
        stepper.step(gap_ns=90_000_000)
        stepper.step(20)
    assert core.state == State.ENABLED and core.stalls == 3  # 0.27 s held up: within the budget
    stepper.step(gap_ns=90_000_000)
    assert core.state == State.FAULT and core.host_fault
    assert "held the control loop up for 0.4 s of the last minute (budget 0.5 % of it; 4 stalls" in \
        core.fault_reason, core.fault_reason
    assert "--rate" in core.fault_reason and "--realtime" in core.fault_reason


def leg_rates(stepper: Stepper) -> tuple[np.ndarray, np.ndarray]:
    """The worst leg rate (mm/s) between set-points sent, and the worst leg acceleration (mm/s²) of each three
    in a row (second differences over the cycle times)."""
    times = np.array([t for t, _ in stepper.setpoints]) / 1e9
    sent = np.array([v for _, v in stepper.setpoints])
    dt = np.diff(times)
    velocity = np.diff(sent, axis=0) / dt[:, None]
    acceleration = 2 * np.diff(velocity, axis=0) / (dt[1:] + dt[:-1])[:, None]
    return np.abs(velocity).max(axis=1), np.abs(acceleration).max(axis=1)


def readings_for(pose: np.ndarray) -> np.ndarray:
    """The leg readings (mm) of a pose on the nominal geometry."""
    from kinematics import readings_for_pose

    readings, inside = readings_for_pose(GEOMETRY, np.array(pose, dtype=np.float64))
    assert inside
    return np.asarray(readings)


def test_cycle_by_cycle_six_silent_encoders_mid_move_brake_it_to_rest_then_it_resumes_to_its_target(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    limits = core.config.limits
    target = GEOMETRY.home + np.array([0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    move = core.move_to(target)
    stepper.step(60)  # cruising
    assert core.state == State.MOVING
    first = len(stepper.setpoints)
    stepper.silence(rig, ALL_LEGS)  # a stall of the link: the loop stays on time, no encoder answers
    stepper.step(60)
    assert core.state == State.MOVING and not core.fault_reason and core.stalls == 1
    velocity, _ = leg_rates(stepper)
    silent = velocity[first:]  # from the first set-point of the silence on
    assert silent[0] > 0.5 * limits.leg_velocity  # still moving at the cruise rate until the stall begins, ...
    peak = int(np.argmax(silent))
    assert peak < core.config.stall_periods
    assert np.all(np.diff(silent[peak:]) <= 1e-9)  # ... then slower cycle by cycle, ...
    sent = np.array([v for _, v in stepper.setpoints])
    np.testing.assert_array_equal(sent[-8:], np.broadcast_to(sent[-1], (8, 6)))  # ... to rest, held there
    stop_cycles = 60 + 60 + 1  # the move would still be under way at the original's time
    assert stop_cycles * PERIOD_NS / 1e9 < move.duration
    assert np.abs(sent[-1] - readings_for(target)).max() > 1.0  # stopped on the path, short of the target
    stepper.silence(rig, ALL_LEGS, on=False)
    stepper.until(State.HOLDING)
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)
    for _ in range(3000):  # the plant follows in real time; the controller waits for it cycle by cycle
        if (since := core.settled_since_ns()) is not None and stepper.now_ns - since >= 50_000_000:
            break
        stepper.step()
    measured = core.measured_pose
    assert core.settled_since_ns() is not None and measured is not None
    np.testing.assert_allclose(measured[:3], target[:3], atol=0.01)
    assert core.state == State.HOLDING and core.stalls == 1 and not core.fault_reason
    velocity, acceleration = leg_rates(stepper)  # before, during and after the stall
    assert velocity.max() <= limits.leg_velocity
    assert acceleration.max() <= limits.leg_acceleration * 1.02  # second differences at the profile's kinks



def test_cycle_by_cycle_a_loop_stall_while_braking_holds_the_last_set_point_and_the_move_still_arrives(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    from hil.loop.trajectory import BrakingMove

    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    target = GEOMETRY.home + np.array([0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    core.move_to(target)
    stepper.step(60)
    stepper.silence(rig, ALL_LEGS)
    stepper.step(10)  # the stall began on the fifth silent cycle: braking since
    assert isinstance(core._move, BrakingMove) and core._move.duration > 0.02  # not at rest yet
    last = len(stepper.setpoints)
    stepper.step(gap_ns=50_000_000)  # the loop itself held up meanwhile: the drives kept their last set-point
    stepper.step(10)
    sent = np.array([v for _, v in stepper.setpoints])
    np.testing.assert_array_equal(sent[last - 1:], np.broadcast_to(sent[last - 1], (len(sent) - last + 1, 6)))
    assert core.state == State.MOVING and not isinstance(core._move, BrakingMove)  # held, not braked on
    stepper.silence(rig, ALL_LEGS, on=False)
    stepper.until(State.HOLDING)
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)  # re-planned to the original target
    velocity, _ = leg_rates(stepper)
    assert velocity.max() <= core.config.limits.leg_velocity
    assert not core.fault_reason


def test_cycle_by_cycle_readings_back_and_gone_again_while_braking_do_not_brake_twice_and_a_stop_clears_it(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    from hil.loop.trajectory import BrakingMove

    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    limits = core.config.limits
    target = GEOMETRY.home + np.array([0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    core.move_to(target)
    stepper.step(60)
    stepper.silence(rig, ALL_LEGS)
    stepper.step(8)
    brake = core._move
    assert isinstance(brake, BrakingMove) and brake.duration > 0.04
    stepper.silence(rig, ALL_LEGS, on=False)
    stepper.step(2)  # readings again, mid-brake: the brake goes on (no re-plan from rest at a non-zero rate)
    assert core._move is brake
    stepper.silence(rig, ALL_LEGS)
    stepper.step(10)  # a second stall: still the same brake
    assert core._move is brake and core.state == State.MOVING and core.stalls == 2
    velocity, acceleration = leg_rates(stepper)
    assert velocity.max() <= limits.leg_velocity and acceleration.max() <= limits.leg_acceleration * 1.02
    core.stop("operator stop", fault=False)  # mid-brake: nothing of it is left
    assert core.state == State.IDLE and core._move is None and core._resync_cycle is None
    stepper.silence(rig, ALL_LEGS, on=False)
    stepper.step(3)
    legs.enable()
    core.take_over()
    core.move_to(target)
    stepper.until(State.HOLDING)
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)


