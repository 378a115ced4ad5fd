"""Reliability, FK at the edges: a pose that fits the readings, or a typed FKError within the iteration limit.

"Never a bad pose" is checked two ways: against the truth where the readings come from a pose (the workspace,
from home or from a bad seed anywhere in the plausibility envelope), and against the readings themselves where
no pose may fit them (random readings, one leg off by up to 300 mm, non-finite or out-of-stroke values).
Near a singular configuration (a derived geometry whose six legs are vertical and parallel at the reference
pose), FK either fails with the singularity named and a huge condition, or returns a pose within what the
readings can resolve there. The control loop turns an FKError into a controlled stop. The error distribution
and iteration counts over the workspace are measured in benchmarks/bench_reliability.py (group `fk_edges`).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from drivers.canopen import LegNetwork
from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from hil.loop.controller import Controller, ControllerConfig, State
from kinematics import (
    DEFAULT_SETTINGS,
    FKError,
    Geometry,
    forward_kinematics,
    load_geometry,
    plausibility_envelope,
    readings_from_poses,
)
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
MAX_ITERATIONS = DEFAULT_SETTINGS.max_iterations
FIT_MM = 1e-8  # a returned pose reproduces the readings to this (the solver stops at 1e-10 mm)


def pose_in(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> st.SearchStrategy[NDArray[np.float64]]:
    """Poses uniformly inside the box [lo, hi] (mm, rad)."""
    return st.tuples(*[st.floats(float(a), float(b)) for a, b in zip(lo, hi, strict=True)]).map(np.array)


def readings_of(geometry: Geometry, pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """The six sensor readings (mm) of one pose."""
    return readings_from_poses(geometry, pose[None])[0]


def fk_or_error(geometry: Geometry, readings: NDArray[np.float64],
                guess: NDArray[np.float64] | None = None) -> NDArray[np.float64] | FKError:
    """FK's pose, or the FKError it raised (anything else fails the test)."""
    try:
        return forward_kinematics(geometry, readings, guess)
    except FKError as error:
        assert 0 <= error.iterations <= MAX_ITERATIONS, error
        assert error.reason and "Jacobian condition" in str(error)
        return error


def assert_fits(geometry: Geometry, pose: NDArray[np.float64], readings: NDArray[np.float64]) -> None:
    """The pose lies in the plausibility envelope and reproduces the readings."""
    lo, hi = plausibility_envelope(geometry)
    assert np.all(pose >= lo) and np.all(pose <= hi), pose
    np.testing.assert_allclose(readings_of(geometry, pose), readings, atol=FIT_MM, rtol=0)


@settings(max_examples=300, deadline=None)
@given(pose=pose_in(GEOMETRY.workspace_min, GEOMETRY.workspace_max),
       seed=st.one_of(st.none(), pose_in(*plausibility_envelope(GEOMETRY))))
def test_over_the_workspace_fk_is_exact_or_a_typed_failure_even_from_a_bad_seed(
        pose: NDArray[np.float64], seed: NDArray[np.float64] | None) -> None:
    readings = readings_of(GEOMETRY, pose)
    result = fk_or_error(GEOMETRY, readings, seed)
    if seed is None:
        assert not isinstance(result, FKError), f"FK from home failed inside the workspace: {result}"
    if isinstance(result, FKError):
        return
    np.testing.assert_allclose(result[:3], pose[:3], atol=1e-6, rtol=0)  # mm
    np.testing.assert_allclose(result[3:], pose[3:], atol=1e-9, rtol=0)  # rad


inconsistent = st.one_of(
    st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in GEOMETRY.stroke]).map(np.array),
    st.tuples(pose_in(GEOMETRY.workspace_min, GEOMETRY.workspace_max), st.integers(0, 5),
              st.floats(-300.0, 300.0).filter(lambda d: abs(d) > 1.0)).map(
        lambda t: readings_of(GEOMETRY, t[0]) + 1.0 * np.eye(6)[t[1]] * t[2]),
)


@settings(max_examples=300, deadline=None)
@given(readings=inconsistent)
def test_readings_no_pose_may_fit_give_a_typed_failure_or_a_pose_that_fits(readings: NDArray[np.float64]) -> None:
    result = fk_or_error(GEOMETRY, readings)
    if not isinstance(result, FKError):
        assert_fits(GEOMETRY, result, readings)


@pytest.mark.parametrize(("value", "reason"), [
    (np.nan, "not finite"), (np.inf, "not finite"), (-0.5, "outside the stroke"), (1e6, "outside the stroke"),
])
def test_non_finite_and_out_of_stroke_readings_fail_at_once_naming_the_leg(value: float, reason: str) -> None:
    readings = readings_of(GEOMETRY, GEOMETRY.home)
    readings[3] = value
    with pytest.raises(FKError, match=reason) as error:
        forward_kinematics(GEOMETRY, readings)
    assert error.value.iterations == 0
    if reason == "outside the stroke":
        assert "leg 4 reads" in str(error.value)


def vertical_legs(geometry: Geometry) -> Geometry:
    """A derived geometry whose six legs are vertical and parallel at x = y = 0, no rotation: singular there."""
    base = geometry.base.copy()
    base[:, 2] = 0.0
    return dataclasses.replace(geometry, name="vertical-legs", base=base, platform=base.copy(),
                               offset=np.full(6, 1500.0), stroke=np.tile([0.0, 1000.0], (6, 1)))


@pytest.mark.parametrize("distance_mm", [0.0, 1e-6, 1e-4, 1e-2, 1.0, 20.0])
@pytest.mark.parametrize("guess", ["home", "near"])
def test_near_a_singular_configuration_fk_fails_typed_or_stays_within_what_the_readings_resolve(
        distance_mm: float, guess: str) -> None:
    singular = vertical_legs(GEOMETRY)
    truth = np.array([distance_mm, 0.0, 1800.0, 0.0, 0.0, 0.0])
    readings = readings_of(singular, truth)
    start = singular.home if guess == "home" else truth + np.array([3.0, -2.0, 5.0, 0.002, 0.0, 0.001])
    result = fk_or_error(singular, readings, start)
    if isinstance(result, FKError):
        assert result.reason == "singular leg Jacobian" and result.condition > 1e6
        assert "move away from the singular configuration" in str(result)
    else:
        # the legs only see |x| to second order: sqrt(2·length·residual tolerance) ≈ 0.6 µm is all they resolve
        assert_fits(singular, result, readings)
        assert np.abs(result - truth).max() <= 1e-3


# --- the control loop: a failing FK stops the platform -------------------------------------------------------


# the shipped CiA 408 drive, by hand from the profile: RPDO1 (0x200 + id) = control word (U16) + axis position
# set-point 0x6600:1 (INT32, µm); status TPDO1 (0x180 + id) = status word + actual. A device answers control
# words R|D (0x09), R|H|D (0x0B), R|M|H|D (0x0F) with the same status pattern (DISABLED, HOLD, ACTIVE).
SETPOINT_IDS = {cp.RPDO1_BASE + nid for nid in cp.DRIVE_NODE_IDS}
HOLD_WORD = c408.CONTROL_WORDS[c408.DeviceState.HOLD]  # D|H|M: the drives hold 0x6614


class ScriptedEncoders:
    """The device side of a virtual bus: twelve heartbeats, and encoder TPDOs answering every SYNC with `readings`."""

    def __init__(self, channel: str, readings: NDArray[np.float64]) -> None:
        self.readings = readings
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-scripted-encoders", daemon=True)
        self._counter = 0
        self.setpoints: list[float] = []  # every set-point frame seen on the bus, mm
        self.control = dict.fromkeys(cp.DRIVE_NODE_IDS, 0x08)  # INIT until told otherwise

    def __enter__(self) -> ScriptedEncoders:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._bus.shutdown()

    def _run(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_heartbeat:
                for node in cp.all_node_ids():
                    self._bus.send(can.Message(arbitration_id=cp.HEARTBEAT_BASE + node, is_extended_id=False,
                                               data=bytes([cp.NMTState.OPERATIONAL])))
                next_heartbeat = time.monotonic() + 0.1
            msg = self._bus.recv(0.01)
            if msg is not None and msg.arbitration_id in SETPOINT_IDS:
                self.control[msg.arbitration_id - cp.RPDO1_BASE] = int.from_bytes(msg.data[:2], "little")
                self.setpoints.append(int.from_bytes(msg.data[2:6], "little", signed=True) / 1000.0)
            if msg is not None and cp.SDO_RX_BASE < msg.arbitration_id < cp.SDO_RX_BASE + 0x80 \
                    and msg.data[0] & 0xE0 == 0x20:  # an expedited download (the hold set-point): confirmed
                self._bus.send(can.Message(arbitration_id=msg.arbitration_id - cp.SDO_RX_BASE + cp.SDO_TX_BASE,
                                           is_extended_id=False, data=bytes([0x60]) + bytes(msg.data[1:4]) + bytes(4)))
            if msg is not None and msg.arbitration_id == cp.SYNC_ID:
                for nid, word in self.control.items():
                    self._bus.send(can.Message(arbitration_id=cp.TPDO1_BASE + nid, is_extended_id=False,
                                               data=(word & 0x0F).to_bytes(2, "little") + bytes(4)))
                self._counter = (self._counter + 1) & cp.ENC_COUNTER_MASK
                values = self.readings
                for leg in range(cp.LEGS):
                    self._bus.send(can.Message(arbitration_id=cp.encoder_tpdo_id(leg), is_extended_id=False,
                                               data=cp.encode_encoder_tpdo(float(values[leg]), self._counter)))


@pytest.fixture
def scripted() -> Iterator[tuple[ScriptedEncoders, LegNetwork]]:
    """Scripted encoders at home and a LegNetwork on the same virtual bus."""
    with ScriptedEncoders("rel-fk", readings_of(GEOMETRY, GEOMETRY.home)) as device, \
            can.Bus(interface="virtual", channel="rel-fk") as bus, \
            LegNetwork(bus, use_canopen_nodes=False) as legs:
        legs.wait_nmt_state(cp.NMTState.OPERATIONAL, 2.0)  # the heartbeats reach the host
        yield device, legs


def test_an_fk_failure_in_the_loop_is_a_controlled_stop_with_no_setpoint_from_a_bad_pose(
        scripted: tuple[ScriptedEncoders, LegNetwork]) -> None:
    device, legs = scripted
    with Controller(legs, GEOMETRY, None, ControllerConfig(stale_cycles=25)) as controller:
        controller.enable()
        time.sleep(0.05)
        home = readings_of(GEOMETRY, GEOMETRY.home)
        device.readings = np.array([0.5, 1179.5, 0.5, 1179.5, 0.5, 1179.5])  # in stroke, fits no pose nearby
        deadline = time.monotonic() + 2.0
        while controller.state != State.FAULT and time.monotonic() < deadline:
            time.sleep(0.005)
        assert controller.state == State.FAULT and "FK failed" in controller.fault_reason
        assert controller.stats.fk_failures >= 1
        time.sleep(0.02)
        count = len(device.setpoints)
        time.sleep(0.05)
        # after the stop the loop repeats each drive's RPDO as last sent (a drive with an RPDO timeout must
        # not fault on the silence): HOLD's control word, and no new set-point
        assert len(device.setpoints) > count and set(device.control.values()) == {HOLD_WORD}, device.control
    sent = np.array(device.setpoints)
    assert len(sent) >= 6 and np.abs(sent - np.resize(home, len(sent))).max() < 0.01  # only the hold set-point
