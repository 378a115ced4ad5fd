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
from hil import logformat as fmt
from hil.controller import Controller, ControllerConfig, ControllerError, State
from hil.logwriter import LogWriter
from hil.session import Endpoints, open_hardware
from kinematics import LimitError, load_geometry
from tests.helpers import DEFAULT_GEOMETRY
from tests.transports import Rig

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
