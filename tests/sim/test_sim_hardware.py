"""Hardware tests, written once and run on every transport: virtual bus, slcan over a pty to a separate sim
process (SocketCAN's own tests are tests/socketcan/). The drivers talk to the simulated legs and CMM exactly as
they would to the real ones."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.cmm import CMM
from drivers.errors import HeartbeatLost, NodeFault, NodeStateError, StaleReadingError
from tests.guest_timing import scaled_s
from tests.transports import Rig

LIVE_S = scaled_s(5.0)  # how long a wait that must succeed may take: a liveness bound, not a timing figure


@pytest.fixture
def legs(rig: Rig) -> Iterator[LegNetwork]:
    """A LegNetwork on a fresh bus, nodes reset, faults cleared, configured by the start-up, all OPERATIONAL."""
    rig.call("clear_faults")
    with rig.open_bus() as bus, LegNetwork(bus) as net:
        net.reset_nodes()
        net.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, LIVE_S)
        net.set_sdo_timeout(scaled_s(0.3))
        net.check_devices()  # the drives' status TPDOs are silent until it configures them
        net.start_nodes()
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        yield net
        net.disable()
    rig.call("clear_faults")


def wait_drive_state(legs: LegNetwork, state: DeviceState, timeout_s: float, which: list[int] | None = None,
                     after_reset: bool = False) -> None:
    """SYNCs until the status TPDOs (every 10th SYNC once the start-up configured them) report `state`;
    `after_reset`: a fault state reported by a TPDO still on its way from before the reset is waited out."""
    deadline = time.monotonic() + timeout_s
    retried: tuple[type[Exception], ...] = (NodeFault, NodeStateError) if after_reset else (NodeStateError,)
    while True:
        legs.send_sync()
        try:
            legs.wait_drive_state(state, 0.002, which)
            return
        except retried:
            if time.monotonic() > deadline:
                raise


class Arrivals:
    """Which encoders sent a TPDO since it was made; subscribed after LegNetwork's own handler, so it sees a frame
    only once the freshness bookkeeping has taken it."""

    def __init__(self, legs: LegNetwork) -> None:
        self._legs = legs
        self._seen: set[int] = set()
        self._cond = threading.Condition()
        for leg in range(cp.LEGS):
            legs.subscribe(cp.encoder_tpdo_id(leg), self._on_frame)

    def close(self) -> None:
        """Unsubscribe."""
        for leg in range(cp.LEGS):
            self._legs.unsubscribe(cp.encoder_tpdo_id(leg), self._on_frame)

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._cond:
            self._seen.add(can_id - cp.TPDO1_BASE)
            self._cond.notify_all()

    def wait(self, legs: set[int]) -> None:
        """Until the encoders of `legs` (1-based) sent a frame."""
        ids = {cp.ENCODER_NODE_IDS[leg - 1] for leg in legs}
        with self._cond:
            assert self._cond.wait_for(lambda: ids <= self._seen, LIVE_S), f"no TPDO from {ids - self._seen}"


def stale_after_answers(legs: LegNetwork, answering: set[int]) -> StaleReadingError:
    """SYNC; once the encoders of `answering` (1-based) have sent their frame for it, the readings of that
    SYNC are complete, so waiting for all six ends at once: ordering and causality, no millisecond bound."""
    arrivals = Arrivals(legs)  # the caller waited for the answers of every earlier SYNC: none is on the way
    try:
        t = legs.send_sync()
        arrivals.wait(answering)
    finally:
        arrivals.close()
    with pytest.raises(StaleReadingError) as err:
        legs.wait_fresh(t, timeout_s=0.0)
    return err.value


class Trace:
    """What `run_cycles` saw: readings (N, 6) mm, SYNC send times (N,) and reception times (N, 6) in
    time.monotonic_ns(), and when the first set-points went out (ns)."""

    def __init__(self) -> None:
        self.readings: list[np.ndarray] = []
        self.sync_ns: list[int] = []
        self.rx_ns: list[np.ndarray] = []
        self.first_setpoint_ns = 0


def run_cycles(legs: LegNetwork, setpoints: np.ndarray, seconds: float, hz: float = 500.0) -> Trace:
    """Drive the loop: SYNC, six fresh readings, set-points."""
    trace = Trace()
    next_t = time.monotonic()
    end = next_t + seconds
    while next_t < end:
        t = legs.send_sync()
        snap = legs.wait_fresh(t, timeout_s=LIVE_S)
        trace.readings.append(snap.readings_mm)
        trace.sync_ns.append(t)
        trace.rx_ns.append(snap.timestamps_ns)
        trace.first_setpoint_ns = trace.first_setpoint_ns or time.monotonic_ns()
        legs.send_setpoints(setpoints)
        next_t += 1.0 / hz
        time.sleep(max(0.0, next_t - time.monotonic()))
    return trace


def test_sdo_nmt_and_readings_match_the_true_legs(rig: Rig, legs: LegNetwork) -> None:
    assert "linear encoder" in legs.device_name(cp.ENCODER_NODE_IDS[0])
    assert "hydraulic axis (CiA 408)" in legs.device_name(cp.DRIVE_NODE_IDS[5])
    legs.set_heartbeat_time(50)
    legs.set_heartbeat_time(cp.HEARTBEAT_MS)
    t = legs.send_sync()
    readings = legs.wait_fresh(t, timeout_s=LIVE_S)
    truth = np.array(rig.call("true_readings"))
    np.testing.assert_allclose(readings.readings_mm, truth, atol=0.005)  # encoder noise 0.5 µm
    assert np.all(readings.timestamps_ns >= t)  # all six were sampled on this SYNC, none is older
    assert legs.health().problems(0.35) == []


def test_enable_setpoints_and_encoders_follow_the_leg_dynamics(rig: Rig, legs: LegNetwork) -> None:
    start = legs.sync_and_wait(timeout_s=LIVE_S).readings_mm
    legs.enable()
    wait_drive_state(legs, DeviceState.ACTIVE, LIVE_S)
    step = np.array([10.0, -10.0, 5.0, -5.0, 8.0, -8.0])
    trace = run_cycles(legs, start + step, seconds=0.5)
    moved = (np.array(trace.readings) - start) / step  # fraction of the step done, per cycle and leg
    # A 15 Hz servo: no jump in the first 4 ms, most of the way after 50 ms, settled at the end. Bounds by
    # causality, whatever the load: a reading received 4 ms after the set-points went out saw at most 4 ms
    # of motion; the set-points took effect before the sim answered the next SYNC (frames are handled in
    # order), so a SYNC sent 50 ms after that answer samples at least 50 ms of motion.
    early = [i for i in range(1, len(moved)) if trace.rx_ns[i].max() - trace.first_setpoint_ns <= 4_000_000]
    assert all(np.all(moved[i] < 0.2) for i in early), moved[early]
    applied_ns = trace.rx_ns[1].min()
    later = next((i for i in range(len(moved)) if trace.sync_ns[i] - applied_ns >= 50_000_000), len(moved) - 1)
    assert np.all(moved[later] > 0.5), moved[later]
    np.testing.assert_allclose(trace.readings[-1], start + step, atol=0.005)
    legs.hold()
    wait_drive_state(legs, DeviceState.HOLD, LIVE_S)
    held = run_cycles(legs, start, seconds=0.1)  # set-points are ignored in HOLD
    np.testing.assert_allclose(held.readings[-1], start + step, atol=0.005)


def test_dropped_and_frozen_encoders_are_stale(rig: Rig, legs: LegNetwork) -> None:
    legs.sync_and_wait(timeout_s=LIVE_S)
    rig.call("drop_encoder", 3)
    err = stale_after_answers(legs, {1, 2, 4, 5, 6})  # the five others answered: leg 3 is the one missing
    assert err.legs == (3,)
    assert len(err.all_ages_s) == 6 and max(err.all_ages_s) == err.ages_s[0]  # the others are fresher
    rig.call("drop_encoder", 3, False)
    rig.call("freeze_encoder", 2)
    err = stale_after_answers(legs, {1, 2, 3, 4, 5, 6})  # leg 2 answers too, with its frozen frame
    assert err.legs == (2,) and "counter frozen" in str(err)
    rig.call("freeze_encoder", 2, False)
    time.sleep(0.03)  # no SYNC meanwhile: every reading is at least 30 ms old
    with pytest.raises(StaleReadingError) as stale:
        legs.latest_readings(max_age_s=0.02)
    assert stale.value.legs == (1, 2, 3, 4, 5, 6)  # all six late together: the host paused, not an encoder
    t = legs.send_sync()
    assert np.all(legs.wait_fresh(t, timeout_s=LIVE_S).timestamps_ns >= t)  # all six fresh again


def test_heartbeat_loss_is_reported(rig: Rig, legs: LegNetwork) -> None:
    max_age_s = scaled_s(0.35)  # heartbeats every 0.1 s
    legs.check_health(max_heartbeat_age_s=max_age_s)
    rig.call("stop_heartbeat", 0x14)
    time.sleep(max_age_s + scaled_s(0.05))
    with pytest.raises(HeartbeatLost) as err:
        legs.check_health(max_heartbeat_age_s=max_age_s)
    assert err.value.node_id == 0x14
    rig.call("stop_heartbeat", 0x14, False)
    time.sleep(scaled_s(0.15))
    legs.check_health(max_heartbeat_age_s=max_age_s)


def test_emcy_faults_a_drive_until_reset(rig: Rig, legs: LegNetwork) -> None:
    legs.enable()
    wait_drive_state(legs, DeviceState.ACTIVE, LIVE_S)
    rig.call("send_emcy", 0x12, 0x5000, 0x01)
    wait_drive_state(legs, DeviceState.FAULT_DISABLED, LIVE_S, [2])
    with pytest.raises(NodeFault, match="leg 2"):
        wait_drive_state(legs, DeviceState.ACTIVE, 0.1)
    time.sleep(0.01)  # the EMCY follows the status TPDO
    health = {n.node_id: n for n in legs.health().nodes}
    assert health[0x12].last_emcy is not None and health[0x12].last_emcy.code == 0x5000
    assert health[0x12].drive_state == DeviceState.FAULT_DISABLED  # fail-safe: valve closed
    with pytest.raises(NodeFault):
        legs.check_health()
    legs.reset_faults()
    assert [DeviceState(legs.drives.read_status(leg) & 0x0F) for leg in range(1, 7)] == [DeviceState.DISABLED] * 6
    wait_drive_state(legs, DeviceState.DISABLED, LIVE_S, after_reset=True)
    time.sleep(0.02)
    legs.check_health()  # the reset EMCY (code 0) cleared it


def test_encoder_alarm_sends_emcy_and_is_not_fresh(rig: Rig, legs: LegNetwork) -> None:
    legs.sync_and_wait(timeout_s=LIVE_S)
    rig.call("encoder_alarm", 6)
    err = stale_after_answers(legs, {1, 2, 3, 4, 5, 6})  # leg 6 answers, with its alarm bit set
    assert err.legs == (6,) and "alarm" in str(err)
    health = {n.node_id: n for n in legs.health().nodes}
    assert health[6].emcy_active and health[6].last_emcy is not None
    assert health[6].last_emcy.code == cp.EMCY_POSITION_SENSOR


def test_stuck_leg_trips_a_following_error(rig: Rig, legs: LegNetwork) -> None:
    start = legs.sync_and_wait(timeout_s=LIVE_S).readings_mm
    legs.enable()
    wait_drive_state(legs, DeviceState.ACTIVE, LIVE_S)
    rig.call("stick_leg", 4)
    run_cycles(legs, start + 20.0, seconds=0.3)
    states = legs.drive_states()
    assert states[3] == DeviceState.FAULT_DISABLED and states.count(DeviceState.ACTIVE) == 5
    health = {n.node_id: n for n in legs.health().nodes}
    assert health[0x14].last_emcy is not None and health[0x14].last_emcy.code == cp.EMCY_FOLLOWING_ERROR
    legs.reset_faults()


def _fit_rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with dst ≈ R·src + t (Kabsch)."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1, 1, d]) @ u.T
    return rot, cd - rot @ cs


def test_cmm_balls_match_the_true_pose_within_noise(rig: Rig) -> None:
    from kinematics import default_geometry_path, load_geometry, rotation_matrix

    nominal = load_geometry(default_geometry_path())
    before = rig.call("cmm_measurements")
    with CMM(rig.endpoints["cmm_port"], timeout_s=scaled_s(2.0)) as cmm:
        assert cmm.identify().startswith("SIMCMM")
        m = cmm.measure()
    assert rig.call("cmm_measurements") == before + 1  # the rig counts what it answered
    truth = rig.call("true_balls")
    pose = np.array(rig.call("true_pose"))
    assert sorted(m.balls) == sorted(truth) == sorted(rig.endpoints["ball_ids"])
    for ball, xyz in m.balls.items():
        np.testing.assert_allclose(xyz, truth[ball], atol=5 * 0.005)  # 5 sigma of the CMM noise
    assert m.duration_s >= 0.09
    # the controller's way: register the CMM frame on the base balls, fit the platform on its balls
    ids_b = sorted(m.base_balls())
    r_cb, t_cb = _fit_rigid(nominal.balls_base, np.array([m.balls[k] for k in ids_b]))
    ids_p = sorted(m.platform_balls())
    platform_in_base = (np.array([m.balls[k] for k in ids_p]) - t_cb) @ r_cb
    r_p, t_p = _fit_rigid(nominal.balls_platform, platform_in_base)
    np.testing.assert_allclose(t_p, pose[:3], atol=0.05)
    np.testing.assert_allclose(r_p, rotation_matrix(pose[3:]), atol=5e-5)


def test_cmm_rejects_spoiled_lines_and_recovers(rig: Rig) -> None:
    with CMM(rig.endpoints["cmm_port"], timeout_s=scaled_s(2.0), retries=1) as cmm:
        rig.call("cmm_fault", corrupt=1, truncate=1, garbage=1, overlong=1)
        m = cmm.measure()  # first answer loses two ball lines, the retry is clean
        assert len(m.balls) == len(rig.endpoints["ball_ids"])
        for reason in ("checksum", "partial", "garbage", "too_long"):
            assert cmm.rejected[reason] >= 1, cmm.rejected
        rig.call("cmm_fault", delay_s=0.5)
        from drivers.errors import CMMTimeout
        with pytest.raises(CMMTimeout):
            cmm.measure(timeout_s=0.3)
        rig.call("cmm_fault", delay_s=0.0)
        time.sleep(0.4)  # the late answer of the timed-out measurement arrives meanwhile
        m = cmm.measure()
        assert len(m.balls) == len(rig.endpoints["ball_ids"])
        assert cmm.rejected["stale"] >= 1


def test_plain_python_can_client_gets_six_tpdos_after_sync(rig: Rig) -> None:
    """No project code on the host side: NMT start and SYNC by hand, six encoder TPDOs come back."""
    with rig.open_bus() as bus:
        bus.send(can.Message(arbitration_id=0, data=[0x01, 0x00], is_extended_id=False))
        time.sleep(scaled_s(0.05))
        while bus.recv(timeout=0.0) is not None:
            pass
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        seen: dict[int, bytes] = {}
        deadline = time.monotonic() + scaled_s(0.5)
        while len(seen) < 6 and time.monotonic() < deadline:
            msg = bus.recv(timeout=0.05)
            if msg is not None and 0x181 <= msg.arbitration_id <= 0x186:
                seen[msg.arbitration_id] = bytes(msg.data)
        bus.send(can.Message(arbitration_id=0, data=[0x80, 0x00], is_extended_id=False))
    assert sorted(seen) == [0x181, 0x182, 0x183, 0x184, 0x185, 0x186]
    assert all(len(d) == 5 for d in seen.values())
