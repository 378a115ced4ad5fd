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

from drivers.canopen import protocol as cp
from hil.log import format as fmt
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig, ControllerError, State
from hil.loop.supervisor import Supervisor
from hil.session import Endpoints, open_hardware
from kinematics import LimitError, load_geometry
from tests.guest_timing import scaled_config, scaled_s, timing_factor
from tests.helpers import DEFAULT_GEOMETRY
from tests.transports import Rig

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
# The defaults: stalls of this shared machine are ridden through, not tolerated. In the emulated guest the
# rate and every bound in seconds follow its timing factor (tests/guest_timing.py).
CONFIG = scaled_config(ControllerConfig())


@pytest.fixture
def session(rig: Rig) -> Iterator[tuple[Controller, io.BytesIO]]:
    """An enabled controller on a fresh connection, logging to memory; faults cleared before and after."""
    rig.call("clear_faults")
    buffer = io.BytesIO()
    with open_hardware(Endpoints.from_json(rig.endpoints), time_scale=timing_factor()) as (_bus, legs, _cmm):
        legs.reset_faults()
        log = LogWriter(buffer)
        controller = Controller(legs, GEOMETRY, log, CONFIG)
        with controller:
            controller.enable(scaled_s(2.0))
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
    controller.wait_settled(scaled_s(10.0))
    assert controller.state == State.HOLDING
    measured = controller.measured_pose
    assert measured is not None
    np.testing.assert_allclose(measured[:3], target[:3], atol=0.01)  # mm
    np.testing.assert_allclose(measured[3:], target[3:], atol=1e-5)  # rad


def test_unreachable_target_is_refused_and_nothing_is_sent(session: tuple[Controller, io.BytesIO]) -> None:
    controller, buffer = session
    time.sleep(scaled_s(0.1))
    before = controller.commanded_pose
    far = GEOMETRY.workspace_max + np.array([1.0, 0, 0, 0, 0, 0])
    with pytest.raises(LimitError, match="refused, nothing sent"):
        controller.move_to(far)
    assert controller.state in (State.ENABLED, State.HOLDING)
    np.testing.assert_array_equal(controller.commanded_pose, before)
    time.sleep(scaled_s(0.1))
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
    "encoder alarm": (("encoder_alarm", 5), "leg 5"),  # its EMCY, or its alarmed readings: whichever first
    "heartbeat loss": (("stop_heartbeat", cp.DRIVE_NODE_IDS[4]), "no heartbeat"),
    "EMCY": (("send_emcy", cp.ENCODER_NODE_IDS[1]), "EMCY"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_injected_fault_leads_to_a_latched_controlled_stop(rig: Rig, session: tuple[Controller, io.BytesIO],
                                                               fault: str) -> None:
    controller, buffer = session
    (call, *args), expected = FAULTS[fault]
    rig.call(call, *args)
    with pytest.raises(ControllerError, match=expected):
        deadline = time.monotonic() + scaled_s(5.0)
        while time.monotonic() < deadline:  # the stop ends a move, or the next: a heartbeat timeout outlasts one
            for lift in (50.0, 0.0):
                controller.move_to(GEOMETRY.home + np.array([0, 0, lift, 0, 0, 0]))
                controller.wait_settled(scaled_s(5.0))
    controller.wait_stopped(scaled_s(2.0))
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
    time.sleep(scaled_s(0.1))
    controller.stop("operator stop", fault=False)
    assert controller.wait_stopped(scaled_s(2.0)) == State.IDLE and controller.fault_reason == ""
    time.sleep(scaled_s(0.05))
    assert controller.state == State.IDLE  # no spurious fault from the frozen set-point
    with pytest.raises(ControllerError, match="stopped while settling: operator stop"):
        controller.wait_settled(scaled_s(1.0))
    controller.enable(scaled_s(2.0))
    target = GEOMETRY.home + np.array([0, 50.0, 0, 0, 0, 0])
    controller.move_to(target)
    controller.wait_settled(scaled_s(10.0))
    measured = controller.measured_pose
    assert measured is not None and np.abs(measured[:3] - target[:3]).max() < 0.01


def test_stuck_leg_trips_the_tracking_bound_or_the_drive(rig: Rig, session: tuple[Controller, io.BytesIO]) -> None:
    controller, _ = session
    rig.call("stick_leg", 4)
    with pytest.raises(ControllerError):
        controller.move_to(GEOMETRY.home + np.array([0, 0, 120.0, 0, 0, 0]))
        controller.wait_settled(scaled_s(5.0))
    controller.wait_stopped(scaled_s(2.0))
    assert controller.state == State.FAULT
    assert "leg 4" in controller.fault_reason or "0x14" in controller.fault_reason


# --- the controller cycle by cycle: `update(now)` with the test's own clock, no loop thread -----------------

def test_stalls_older_than_a_minute_leave_the_budget() -> None:
    supervisor = Supervisor(ControllerConfig(rate_hz=500.0, max_stalled_fraction=0.005,
                                             max_stalls_per_min=2))  # 0.3 s, 2; 60 periods = 0.12 s
    period = supervisor.config.period_ns
    for cycle, start_s in enumerate((0, 30, 61, 92, 123, 154)):  # 0.12 s each; never more than two in a minute
        assert supervisor.timing(cycle, 60 * period, start_s * 1_000_000_000) is None, start_s
        supervisor.end_cycle()
        supervisor.end_cycle()
    reason = supervisor.timing(9, 60 * period, 155 * 1_000_000_000)  # a third within the minute: 0.36 s
    assert reason is not None and "held the control loop up for 0.4 s of the last minute" in reason, reason
    assert "3 stalls" in reason


def _heartbeat_health(last_heard_s: dict[int, float], now_s: float) -> Any:
    """The network's health at `now_s` with each node last heard at `last_heard_s[node]` (s)."""
    from drivers.canopen.health import NetworkHealth, NodeHealth

    nodes = tuple(NodeHealth(nid, "drive" if nid in cp.DRIVE_NODE_IDS else "encoder", nid & 0x0F, None,
                             now_s - heard, False, None, 0, None, None) for nid, heard in last_heard_s.items())
    return NetworkHealth(nodes, 0, 0, 0, 0, "")


def test_heartbeats_falling_late_one_by_one_in_a_silence_are_ridden_a_node_lost_while_others_beat_is_not() -> None:
    """Nodes beat 0.1 s apart out of phase. When the whole link goes quiet (the simulator's process stopped, the
    adapter held up), the node that beat first is late first while the others are not yet: that is the link's
    silence, not that node's loss. A node is lost once another is heard after its heartbeat was due."""
    config = ControllerConfig()
    limit = config.heartbeat_timeout_s
    node_ids = [*cp.ENCODER_NODE_IDS, *cp.DRIVE_NODE_IDS]
    phases = {nid: 0.008 * i for i, nid in enumerate(node_ids)}  # beats at k * 0.1 + phase
    silence_from = 1.0  # nothing heard from then on

    def last_heard(nid: int, now: float, dead_from: float = np.inf) -> float:
        beats = np.arange(phases[nid], min(now, silence_from, dead_from), 0.1)
        return float(beats[-1])

    supervisor, some_late_others_not = Supervisor(config), 0
    for now in np.arange(1.2, 1.0 + limit + 0.5, 0.01):  # first late ~0.35 s after its last beat; others later
        health = _heartbeat_health({nid: last_heard(nid, now) for nid in node_ids}, now)
        late = health.node_faults(limit)
        if late:
            some_late_others_not += len(late) < len(node_ids)
            assert supervisor.heartbeats_late(late, health.nodes, limit, int(now * 1e9)) is None, now
    assert some_late_others_not >= 5  # the case that must not stop: late ones while the others are not yet
    health = _heartbeat_health({nid: last_heard(nid, 2.5) for nid in node_ids}, 2.5)
    reason = supervisor.heartbeats_late(health.node_faults(limit), health.nodes, limit, int(2.5e9))
    assert reason is not None and "no heartbeat from any of the 12 nodes" in reason, reason  # silent for good

    supervisor = Supervisor(config)
    lost = cp.DRIVE_NODE_IDS[4]
    dead_from, silence_from = 0.5, np.inf  # the drive of leg 5 stops beating; the others go on
    faults: list[tuple[float, str]] = []
    for now in np.arange(0.6, 1.2, 0.01):
        health = _heartbeat_health({nid: last_heard(nid, now, dead_from if nid == lost else np.inf)
                                    for nid in node_ids}, now)
        late = health.node_faults(limit)
        reason = supervisor.heartbeats_late(late, health.nodes, limit, int(now * 1e9)) if late else None
        if reason is not None:
            faults.append((now, reason))
    assert faults and "drive of leg 5 (node 0x15): no heartbeat" in faults[0][1], faults
    last_beat = last_heard(lost, 1.0, dead_from)
    assert faults[0][0] - last_beat < limit + 0.1, (faults[0][0], last_beat)  # found within a beat of the timeout


def test_a_simulator_process_stopped_mid_move_is_ridden_through_and_the_move_completes() -> None:
    """The far end stands still (SIGSTOP of the sim process, which runs the drives too) for 300 ms while the
    loop runs on time: the set-points are braked to rest instead of running on ahead of the frozen legs (60 mm
    at this speed, over the 40 mm tracking bound), and once the readings are back the move goes on to its target.

    The legs move at up to 200 mm/s here, not 450: the brake begins `stall_periods` cycles after the readings
    stop, later when the loop itself runs late meanwhile (those cycles are the host's, hil/loop/supervisor.py), and
    the set-points go that much further at full speed (docs/controller.md)."""
    import dataclasses
    import os
    import signal

    from hil.loop.trajectory import MotionLimits
    from hil.session import SimProcess

    # the nodes' heartbeats (every 0.1 s) stop with the process: a 0.3 s stop leaves them up to 0.4 s old, over
    # the 0.35 s bound, and one node's late beat would be a fault (seen once under load); the bound here is the
    # stop plus two periods, as this test is about the readings' stall
    config = dataclasses.replace(CONFIG, limits=MotionLimits(leg_velocity=200.0),
                                 heartbeat_timeout_s=max(CONFIG.heartbeat_timeout_s, 0.5))
    buffer = io.BytesIO()
    sim = SimProcess(seed=5, extra_args=("--cmm-time", "0.1"))
    with sim as endpoints, open_hardware(endpoints) as (_bus, legs, _cmm), LogWriter(buffer) as log:
        legs.reset_faults()
        controller = Controller(legs, GEOMETRY, log, config)
        with controller:
            controller.enable()
            target = GEOMETRY.home + np.array([0.0, 0.0, 150.0, 0.0, 0.0, 0.0])
            move = controller.move_to(target)
            assert move.duration > 0.6
            time.sleep(0.1)  # cruising
            assert sim.process is not None
            os.kill(sim.process.pid, signal.SIGSTOP)
            try:
                time.sleep(0.3)
                assert controller.state == State.MOVING
            finally:
                os.kill(sim.process.pid, signal.SIGCONT)
            controller.wait_settled(10.0)
            assert controller.state == State.HOLDING and not controller.fault_reason and controller.stalls >= 1
            np.testing.assert_allclose(controller.commanded_pose, target, atol=1e-12)
            measured = controller.measured_pose
            assert measured is not None and np.abs(measured[:3] - target[:3]).max() < 0.01
            controller.disable()
    events = [m["message"] for m in messages(buffer, fmt.TOPIC_EVENTS)]
    assert any("host stall ridden through" in e and "cycles without readings" in e for e in events), events
