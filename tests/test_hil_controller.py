"""The controller on every transport: moves and settles, refuses unreachable targets, stops on every fault."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from drivers import can_protocol as cp
from drivers.legs import LegNetwork
from hil import logformat as fmt
from hil.controller import Controller, ControllerConfig, ControllerError, State
from hil.cycle import CycleController
from hil.logwriter import LogWriter
from hil.session import Endpoints, open_hardware
from kinematics import LimitError, load_geometry
from tests.helpers import DEFAULT_GEOMETRY
from tests.transports import Rig, VirtualRig

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
# Generous stale/overrun limits: the tests share two cores with the simulator; the fault tests set their own.
CONFIG = ControllerConfig(stale_cycles=25, overrun_limit=50)


@pytest.fixture
def session(rig: Rig) -> Iterator[tuple[Controller, io.BytesIO]]:
    """An enabled controller on a fresh connection, logging to memory; faults cleared before and after."""
    rig.call("clear_faults")
    buffer = io.BytesIO()
    with open_hardware(Endpoints.from_json(rig.endpoints)) as (_bus, legs, _cmm):
        legs.reset_faults()
        log = LogWriter(buffer)
        controller = Controller(legs, GEOMETRY, log, CONFIG)
        with controller:
            controller.enable()
            yield controller, buffer
            controller.disable()
        log.finish()
    rig.call("clear_faults")
    buffer.seek(0)


def messages(buffer: io.BytesIO, topic: str) -> list[dict[str, Any]]:
    buffer.seek(0)
    return [json.loads(m[2].data) for m in make_reader(buffer).iter_messages(topics=[topic])]


def test_moves_to_a_target_and_settles_there(session: tuple[Controller, io.BytesIO]) -> None:
    controller, _ = session
    target = GEOMETRY.home + np.array([60.0, -40.0, 80.0, 0.05, -0.03, 0.04])
    move = controller.move_to(target)
    assert controller.state == State.MOVING and move.duration > 0
    controller.wait_settled(10.0)
    assert controller.state == State.HOLDING
    measured = controller.measured_pose
    assert measured is not None
    np.testing.assert_allclose(measured[:3], target[:3], atol=0.01)  # mm
    np.testing.assert_allclose(measured[3:], target[3:], atol=1e-5)  # rad


def test_unreachable_target_is_refused_and_nothing_is_sent(session: tuple[Controller, io.BytesIO]) -> None:
    controller, buffer = session
    time.sleep(0.1)
    before = controller.commanded_pose
    far = GEOMETRY.workspace_max + np.array([1.0, 0, 0, 0, 0, 0])
    with pytest.raises(LimitError, match="refused, nothing sent"):
        controller.move_to(far)
    assert controller.state in (State.ENABLED, State.HOLDING)
    np.testing.assert_array_equal(controller.commanded_pose, before)
    time.sleep(0.1)
    controller.log.finish()  # type: ignore[union-attr]
    setpoints = np.array([m["setpoints_mm"] for m in messages(buffer, fmt.TOPIC_SETPOINTS)])
    assert len(setpoints) > 10
    assert np.abs(setpoints - setpoints[0]).max() < 1e-9  # only the hold set-point was ever sent
    sent = {f["id"] for m in messages(buffer, fmt.TOPIC_CAN_TX) for f in m["frames"]}
    received = {f["id"] for m in messages(buffer, fmt.TOPIC_CAN_RX) for f in m["frames"]}
    assert cp.SYNC_ID in sent and {cp.RPDO1_BASE + n for n in cp.DRIVE_NODE_IDS} <= sent
    assert {cp.TPDO1_BASE + n for n in cp.ENCODER_NODE_IDS} <= received


FAULTS = {
    "stale encoder": (("drop_encoder", 3), "stale encoder data"),
    "frozen encoder": (("freeze_encoder", 2), "stale encoder data"),
    "encoder alarm": (("encoder_alarm", 5), "EMCY"),
    "heartbeat loss": (("stop_heartbeat", cp.DRIVE_NODE_IDS[4]), "heartbeat"),
    "EMCY": (("send_emcy", cp.ENCODER_NODE_IDS[1]), "EMCY"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_injected_fault_leads_to_a_latched_controlled_stop(rig: Rig, session: tuple[Controller, io.BytesIO],
                                                               fault: str) -> None:
    controller, buffer = session
    (call, *args), expected = FAULTS[fault]
    rig.call(call, *args)
    with pytest.raises(ControllerError, match=expected):
        controller.move_to(GEOMETRY.home + np.array([0, 0, 50.0, 0, 0, 0]))
        controller.wait_settled(5.0)
    controller.wait_stopped(2.0)
    assert controller.state == State.FAULT and expected in controller.fault_reason
    with pytest.raises(ControllerError, match="needs ENABLED or HOLDING, not FAULT"):
        controller.move_to(GEOMETRY.home)  # latched
    controller.log.finish()  # type: ignore[union-attr]
    events = [m["message"] for m in messages(buffer, fmt.TOPIC_EVENTS)]
    assert any("-> FAULT" in e and expected in e for e in events)
    states = [m["state"] for m in messages(buffer, fmt.TOPIC_STATE)]
    assert states[-2:] == ["STOPPING", "FAULT"]
    rig.call("clear_faults")
    controller.legs.reset_faults()
    controller.reset_fault()
    assert controller.state == State.IDLE


def test_an_operator_stop_mid_move_holds_without_a_fault_and_enable_takes_over(
        session: tuple[Controller, io.BytesIO]) -> None:
    controller, _ = session
    controller.move_to(GEOMETRY.home + np.array([150.0, 0, 100.0, 0, 0, 0]))
    time.sleep(0.1)
    controller.stop("operator stop", fault=False)
    assert controller.wait_stopped(2.0) == State.IDLE and controller.fault_reason == ""
    time.sleep(0.05)
    assert controller.state == State.IDLE  # no spurious fault from the frozen set-point
    with pytest.raises(ControllerError, match="stopped while settling: operator stop"):
        controller.wait_settled(1.0)
    controller.enable()
    target = GEOMETRY.home + np.array([0, 50.0, 0, 0, 0, 0])
    controller.move_to(target)
    controller.wait_settled(10.0)
    measured = controller.measured_pose
    assert measured is not None and np.abs(measured[:3] - target[:3]).max() < 0.01


def test_stuck_leg_trips_the_tracking_bound_or_the_drive(rig: Rig, session: tuple[Controller, io.BytesIO]) -> None:
    controller, _ = session
    rig.call("stick_leg", 4)
    with pytest.raises(ControllerError):
        controller.move_to(GEOMETRY.home + np.array([0, 0, 120.0, 0, 0, 0]))
        controller.wait_settled(5.0)
    controller.wait_stopped(2.0)
    assert controller.state == State.FAULT
    assert "leg 4" in controller.fault_reason or "0x14" in controller.fault_reason


# --- the controller cycle by cycle: `update(now)` with the test's own clock, no loop thread -----------------

PERIOD_NS = CONFIG.period_ns


class Stepper:
    """Runs `CycleController.update` one cycle at a time on a clock the test advances (ns)."""

    def __init__(self, core: CycleController, legs: LegNetwork) -> None:
        self.core, self.legs = core, legs
        self.now_ns = time.monotonic_ns()
        self.silent: set[int] = set()  # legs (1-based) that are not expected to answer a SYNC

    def answers_arrived(self, timeout_s: float = 2.0) -> bool:
        """Wait until every leg that should answer the last SYNC has answered (an event, not a pause)."""
        since, expected = self.core.last_sync_ns, [leg - 1 for leg in range(1, 7) if leg not in self.silent]
        deadline = time.monotonic() + timeout_s
        while since and not all(self.legs.latest_readings().timestamps_ns[expected] >= since):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.0002)
        return True

    def step(self, cycles: int = 1, gap_ns: int = 0) -> None:
        """`cycles` cycles; the first comes `gap_ns` later than its deadline (a stall of the host)."""
        for k in range(cycles):
            assert self.answers_arrived(), "the simulator did not answer the SYNC"
            self.now_ns += PERIOD_NS + (gap_ns if k == 0 else 0)
            self.core.update(self.now_ns)


@pytest.fixture
def stepped() -> Iterator[tuple[Stepper, VirtualRig, list[tuple[int, int]]]]:
    """An enabled CycleController on the in-process simulator (virtual bus), the rig, and the set-points sent."""
    rig = VirtualRig(channel="cycle-by-cycle")
    sent: list[tuple[int, int]] = []  # (CAN id, time.monotonic_ns()) of every frame sent
    try:
        with open_hardware(Endpoints.from_json(rig.endpoints)) as (_bus, legs, _cmm):
            legs.reset_faults()
            legs.add_frame_tap(lambda direction, can_id, _data, t: sent.append((can_id, t)) if direction == "tx"
                               else None)
            core = CycleController(legs, GEOMETRY, None, ControllerConfig())  # the default thresholds
            core.prepare()
            stepper = Stepper(core, legs)
            stepper.step(3)  # IDLE: SYNC, readings, FK
            assert core.state == State.IDLE and core.measured_pose is not None
            legs.enable()
            core.take_over()
            assert core.state == State.ENABLED
            yield stepper, rig, sent
            if core.state in (State.ENABLED, State.HOLDING):
                core.disable()
    finally:
        rig.close()


def setpoint_frames(sent: list[tuple[int, int]], after_ns: int = 0) -> int:
    """How many set-point frames (leg 1's RPDO) were sent after `after_ns`."""
    return sum(1 for can_id, t in sent if can_id == cp.RPDO1_BASE + cp.DRIVE_NODE_IDS[0] and t > after_ns)


def test_cycle_by_cycle_a_move_ends_on_its_planned_cycle(
        stepped: tuple[Stepper, VirtualRig, list[tuple[int, int]]]) -> None:
    stepper, _, sent = stepped
    core = stepper.core
    target = GEOMETRY.home + np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.01])
    move = core.move_to(target)
    cycles = int(np.ceil(move.duration * 1e9 / PERIOD_NS))  # the move starts on the next cycle's deadline
    stepper.step(cycles)
    assert core.state == State.MOVING  # one cycle short of the end of the profile, on the test's clock
    stepper.step()
    assert core.state == State.HOLDING
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-12)
    before = setpoint_frames(sent)
    stepper.step(5)
    assert setpoint_frames(sent) - before == 5  # one set-point per cycle, holding the target
    for _ in range(3000):  # the plant follows in real time; the controller waits for it cycle by cycle
        if (since := core.settled_since_ns()) is not None and stepper.now_ns - since >= 50_000_000:
            break
        stepper.step()
    measured = core.measured_pose
    assert core.settled_since_ns() is not None and measured is not None
    np.testing.assert_allclose(measured[:3], target[:3], atol=0.01)


def test_cycle_by_cycle_a_silent_encoder_stops_on_the_kth_stale_cycle(
        stepped: tuple[Stepper, VirtualRig, list[tuple[int, int]]]) -> None:
    stepper, rig, sent = stepped
    core = stepper.core
    stepper.step(5)
    assert stepper.answers_arrived()
    rig.call("drop_encoder", 3)
    stepper.silent = {3}
    stepper.step()  # takes the last full set of readings; its SYNC goes unanswered by leg 3
    k = core.config.stale_cycles
    stepper.step(k - 1)
    assert core.state == State.ENABLED and core.supervisor.stale_in_a_row == k - 1
    stopped_after = time.monotonic_ns()
    stepper.step()  # the k-th cycle in a row without leg 3
    assert core.state == State.FAULT and f"stale encoder data for {k} cycles" in core.fault_reason
    assert "3" in core.fault_reason
    stepper.step(3)
    assert setpoint_frames(sent, stopped_after) == 0  # latched: nothing after the stop
    rig.call("clear_faults")
