"""Reliability, faults on the CAN side: every fault ends in a latched controlled stop, measured from the log.

Each case runs the real controller on a rig (virtual bus in this process, slcan over a pty to a separate sim
process; SocketCAN's own tests are tests/socketcan/), injects one fault and reads the figures back from the MCAP log:
the controller logs every received and sent frame (/can/rx, /can/tx, `time.monotonic_ns()` at the host), so
"last good frame -> HOLD command" and "HOLD command -> all six drives report HOLD" are measured on the host's
own clock. `run_fault` is reused by benchmarks/bench_reliability.py for the medians quoted in
docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from mcap.reader import make_reader

from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.errors import BusError
from hil.log import format as fmt
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig, State
from hil.session import Endpoints, SimProcess, open_hardware
from kinematics import load_geometry
from tests.guest_timing import scaled_config, scaled_s, timing_factor
from tests.helpers import DEFAULT_GEOMETRY, wait_for
from tests.transports import Rig, VirtualRig

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
CONFIG = scaled_config(ControllerConfig())  # the guest's rate and bounds: its timing factor
# CiA 408, written from the profile: the shipped drive's RPDO1 (0x200 + id) starts with the control word,
# HOLD = R|H|D = 0x000B; its status TPDO1 (0x180 + id) starts with the status word, HOLD = bits 3..0 1011.
HOLD = "0b00"
HOLD_STATUS = 0b1011
DRIVE_STATUS_IDS = {cp.drive_status_id(leg) for leg in range(cp.LEGS)}
CONTROL_IDS = {cp.RPDO1_BASE + nid for nid in cp.DRIVE_NODE_IDS}


@dataclass
class FaultFigures:
    """What one injected fault did: reason, reference time, HOLD time, drives-in-HOLD time (monotonic ns)."""

    fault: str
    reason: str
    reference_ns: int  # the last good frame (or the injection, for faults without a frame)
    hold_ns: int  # first HOLD control word on the wire
    stopped_ns: int  # all six drives report HOLD (0 if they could not answer)
    setpoints_after_reference: int  # set-points sent after the reference and before the HOLD
    host_cycles: int = 0  # cycles meanwhile with all six readings late (the host's or the link's, not a leg's)
    stale_cycles: int = 5  # k of the controller that stopped
    drive_states: tuple[str, ...] = ()  # what the drives reported last, when the test stopped waiting for HOLD

    @property
    def detect_ms(self) -> float:
        """Reference -> HOLD command, ms."""
        return (self.hold_ns - self.reference_ns) / 1e6

    @property
    def stop_ms(self) -> float:
        """HOLD command -> all drives in HOLD, ms (nan if not seen)."""
        return (self.stopped_ns - self.hold_ns) / 1e6 if self.stopped_ns else math.nan


def log_messages(buffer: io.BytesIO, topic: str) -> list[dict[str, Any]]:
    """The payloads of one topic of an in-memory log."""
    buffer.seek(0)
    return [json.loads(m[2].data) for m in make_reader(buffer).iter_messages(topics=[topic])]


Injector = Callable[[Rig, LegNetwork], int]  # injects the fault, returns its time.monotonic_ns()
# Reference frame: (CAN id, predicate on the data hex or None) whose last occurrence before the HOLD counts.
Reference = tuple[int, Callable[[str, str | None], bool]] | None


def _call(name: str, *args: Any) -> Injector:
    def inject(rig: Rig, legs: LegNetwork) -> int:
        now = time.monotonic_ns()
        rig.call(name, *args)
        return now
    return inject


def _counter_changed(data: str, previous: str | None) -> bool:
    return previous is None or (int(data[8:10], 16) & cp.ENC_COUNTER_MASK) != (int(previous[8:10], 16)
                                                                                & cp.ENC_COUNTER_MASK)


def _error_frames(rig: Rig, legs: LegNetwork) -> int:
    with can.Bus(interface="virtual", channel=rig.endpoints["can_channel"]) as bus:
        now = time.monotonic_ns()
        bus.send(can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8)))
    return now


def _handler_exception(rig: Rig, legs: LegNetwork) -> int:
    def broken(can_id: int, data: bytearray, timestamp: float) -> None:
        raise RuntimeError("injected: handler bug")

    now = time.monotonic_ns()
    legs.subscribe(cp.encoder_tpdo_id(0), broken)
    return now


# name -> (injector, reference frame, expected words in the fault reason)
FAULTS: dict[str, tuple[Injector, Reference, str]] = {
    "encoder dropped": (_call("drop_encoder", 3), (cp.encoder_tpdo_id(2), lambda d, p: True),
                        "stale encoder data"),
    "encoder frozen": (_call("freeze_encoder", 2), (cp.encoder_tpdo_id(1), _counter_changed),
                       "stale encoder data"),
    "encoder alarm": (_call("encoder_alarm", 5), (cp.encoder_tpdo_id(4), lambda d, p: not int(d[8:10], 16)
                                                  & cp.ENC_ALARM), "leg 5"),
    "heartbeat lost": (_call("stop_heartbeat", cp.DRIVE_NODE_IDS[4]),
                       (cp.HEARTBEAT_BASE + cp.DRIVE_NODE_IDS[4], lambda d, p: True), "no heartbeat"),
    "EMCY": (_call("send_emcy", cp.ENCODER_NODE_IDS[1]), (cp.EMCY_BASE + cp.ENCODER_NODE_IDS[1], lambda d, p: True),
             "EMCY"),
    "handler exception": (_handler_exception, None, "handlers failed"),
}


# Only where the transport carries them: the slcan (Lawicel) protocol has no error frames.
EXTRA_FAULTS: dict[str, tuple[Injector, Reference, str]] = {
    "CAN error frame": (_error_frames, None, "error frame"),
}


def _analyse(fault: str, buffer: io.BytesIO, inject_ns: int, reference: Reference, reason: str) -> FaultFigures:
    tx = [f for m in log_messages(buffer, fmt.TOPIC_CAN_TX) for f in m["frames"]]  # one message per cycle
    rx = [f for m in log_messages(buffer, fmt.TOPIC_CAN_RX) for f in m["frames"]]
    holds = [m["t_ns"] for m in tx if m["id"] in CONTROL_IDS and m["data"][:4] == HOLD and m["t_ns"] >= inject_ns]
    assert holds, f"{fault}: no HOLD command was sent after the fault"
    hold_ns = holds[0]
    reference_ns = inject_ns
    if reference is not None:
        can_id, good = reference
        previous: str | None = None
        last = None
        for m in rx:
            if m["id"] != can_id or m["t_ns"] > hold_ns:
                continue
            if good(m["data"], previous):
                last = m["t_ns"]
            previous = m["data"]
        assert last is not None, f"{fault}: no good reference frame 0x{can_id:03X} before the HOLD"
        reference_ns = last
    in_hold: dict[int, int] = {}
    for m in rx:
        if m["id"] in DRIVE_STATUS_IDS and m["t_ns"] >= hold_ns and m["id"] not in in_hold:
            word = int.from_bytes(bytes.fromhex(m["data"])[:2], "little")
            if word & 0x000F == HOLD_STATUS:
                in_hold[m["id"]] = m["t_ns"]
    stopped_ns = max(in_hold.values()) if len(in_hold) == cp.LEGS else 0
    setpoints = [m for m in log_messages(buffer, fmt.TOPIC_SETPOINTS) if reference_ns < m["t_ns"] < hold_ns]
    return FaultFigures(fault, reason, reference_ns, hold_ns, stopped_ns, len(setpoints))


def run_fault(rig: Rig, fault: str, config: ControllerConfig = CONFIG) -> FaultFigures:
    """Enable the controller on `rig`, inject `fault` while holding, wait for the latched stop, measure it.

    Once, with no retry: a stall of this shared machine before the injection is the host's, ridden through.
    """
    inject, reference, expected = EXTRA_FAULTS.get(fault) or FAULTS[fault]
    rig.call("clear_faults")
    buffer = io.BytesIO()
    with open_hardware(Endpoints.from_json(rig.endpoints), time_scale=timing_factor()) as (_bus, legs, _cmm):
        legs.reset_faults()
        with LogWriter(buffer) as log, Controller(legs, GEOMETRY, log, config) as controller:
            controller.enable(scaled_s(2.0))
            controller.move_to(GEOMETRY.home + np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0]))
            controller.wait_settled(scaled_s(5.0))
            time.sleep(scaled_s(0.05))
            before, early = controller.state, controller.fault_reason
            supervisor = controller.core.supervisor  # cycles with all six late count toward no leg's k
            forgiven_before = supervisor.host_stale_cycles
            inject_ns = inject(rig, legs)
            deadline = time.monotonic() + scaled_s(3.0)
            while controller.state != State.FAULT and time.monotonic() < deadline:
                time.sleep(0.005)
            reason = controller.fault_reason
            state = controller.state
            forgiven = supervisor.host_stale_cycles - forgiven_before + supervisor.all_stale_in_a_row
            # the drives report HOLD on the SYNCs that follow (in the guest up to ~18 s later at factor 11)
            deadline = time.monotonic() + scaled_s(6.0)
            while time.monotonic() < deadline and legs.drive_states() != [DeviceState.HOLD] * cp.LEGS:
                time.sleep(0.005)
            drive_states = legs.drive_states()
            cycles, deadline = controller.stats.cycles, time.monotonic() + scaled_s(1.0)
            while controller.stats.cycles < cycles + 2 and time.monotonic() < deadline:
                time.sleep(0.005)  # ... and the cycles after that put their frames in the log
        legs.reset_faults()
    rig.call("clear_faults")
    assert before == State.HOLDING, f"{fault}: {before.value} before the injection: {early}"
    assert state == State.FAULT, f"{fault}: no controlled stop within {scaled_s(3.0):g} s (state {state.value})"
    assert expected in reason, f"{fault}: stopped for another reason: {reason}"
    return replace(_analyse(fault, buffer, inject_ns, reference, reason), host_cycles=forgiven,
                   stale_cycles=config.stale_cycles, drive_states=tuple(d.name if d is not None else "none" for d in drive_states))


def check_and_show(rig_name: str, figures: FaultFigures, capsys: pytest.CaptureFixture[str]) -> None:
    """The common assertions on a measured stop, and its figures on the terminal."""
    assert figures.hold_ns > figures.reference_ns
    assert figures.stopped_ns > figures.hold_ns, ("the six drives did not all report HOLD after the command in "
                                                  f"the log; they reported {figures.drive_states} last")
    if figures.fault in ("encoder dropped", "encoder frozen"):
        # k = stale_cycles: at most k set-points leave after the last good reading (one more for the pipeline),
        # and one for each cycle with all six late (the host's or the link's: such cycles count toward no leg)
        assert figures.setpoints_after_reference <= figures.stale_cycles + 1 + figures.host_cycles, figures
    with capsys.disabled():
        print(f"\n  [{rig_name}] {figures.fault}: detected in {figures.detect_ms:.1f} ms, drives in HOLD "
              f"{figures.stop_ms:.1f} ms later, {figures.setpoints_after_reference} set-points after the "
              f"reference ({figures.host_cycles} cycles with all six late); reason: {figures.reason[:80]}")


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_fault_is_detected_and_the_drives_hold(rig: Rig, fault: str, capsys: pytest.CaptureFixture[str]) -> None:
    check_and_show(rig.name, run_fault(rig, fault), capsys)


def test_can_error_frames_stop_the_controller(capsys: pytest.CaptureFixture[str]) -> None:
    rig = VirtualRig(channel="rel-error-frames")
    try:
        check_and_show(rig.name, run_fault(rig, "CAN error frame"), capsys)
    finally:
        rig.close()


def test_a_killed_simulator_process_stops_the_controller() -> None:
    """The far end of the adapter vanishes (SIGKILL of the sim process): the next SYNC, a stale reading or a
    receive failure stops the controller, and check_health() reports the dead link."""
    from drivers.can.slcan import FastSlcanBus

    sim = SimProcess(seed=3, extra_args=("--cmm-time", "0.1"))
    endpoints = sim.start()
    bus = FastSlcanBus(channel=endpoints.can_channel, bitrate=endpoints.can_bitrate, sleep_after_open=0)
    try:
        with LegNetwork(bus) as legs:
            legs.start_nodes()
            legs.wait_nmt_state(cp.NMTState.OPERATIONAL, 3.0)
            controller = Controller(legs, GEOMETRY, None, CONFIG)
            with controller:
                controller.enable()
                assert sim.process is not None
                os.kill(sim.process.pid, signal.SIGKILL)
                killed = time.monotonic_ns()
                assert wait_for(lambda: controller.state == State.FAULT, 3.0)
                detect_ms = (time.monotonic_ns() - killed) / 1e6
                reason = controller.fault_reason
                assert any(why in reason.lower() for why in ("stale encoder data", "could not write", "can interface")), \
                    reason
                assert wait_for(lambda: legs.health().receive_errors > 0, 2.0)
                with pytest.raises(BusError, match="receiving from the CAN interface failed"):
                    legs.check_health(math.inf)
        print(f"\n  sim killed: FAULT after {detect_ms:.1f} ms: {reason[:80]}")
    finally:
        try:
            bus.shutdown()
        except can.CanError:  # the port's far end is gone; close what is left
            bus._is_shutdown = True
            with contextlib.suppress(OSError):
                bus.serialPortOrig.close()
        sim.stop()


# --- the receive side of LegNetwork, on real python-can buses -------------------------------------------


class DyingVirtualBus(VirtualBus):
    """A real virtual bus whose recv raises SystemExit once `die` is set: the receive thread's death."""

    die = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.die:
            raise SystemExit("injected: receive thread killed")
        result: tuple[can.Message | None, bool] = super()._recv_internal(timeout)
        return result


def test_error_frames_are_counted_and_raise_once_per_check() -> None:
    with can.Bus(interface="virtual", channel="rel-errframes") as host, \
            can.Bus(interface="virtual", channel="rel-errframes") as other, \
            LegNetwork(host, use_canopen_nodes=False, poll_s=0.01) as legs:
        legs.check_health(math.inf)  # nothing yet (no heartbeats needed with an infinite age)
        for _ in range(3):
            other.send(can.Message(arbitration_id=0x20000004, is_error_frame=True))
        assert wait_for(lambda: legs.health().error_frames == 3)
        with pytest.raises(BusError, match=r"3 CAN error frames since the last check \(3 in all"):
            legs.check_health(math.inf)
        legs.check_health(math.inf)  # reported once, not again
        assert "error frame" in legs.health().last_error and any("3 CAN error frames" in p
                                                                 for p in legs.health().problems(math.inf))


def test_a_failing_handler_in_the_receive_thread_raises_and_the_thread_lives_on(
        caplog: pytest.LogCaptureFixture) -> None:
    with can.Bus(interface="virtual", channel="rel-handler") as host, \
            can.Bus(interface="virtual", channel="rel-handler") as other, \
            LegNetwork(host, use_canopen_nodes=False, poll_s=0.01) as legs:
        calls = []

        def broken(can_id: int, data: bytearray, timestamp: float) -> None:
            calls.append(can_id)
            raise ZeroDivisionError("injected")

        legs.subscribe(0x123, broken)
        with caplog.at_level(logging.ERROR, logger="drivers.canopen.legs"):
            other.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
            assert wait_for(lambda: legs.health().callback_errors == 1)
        assert "ZeroDivisionError" in caplog.text and "Traceback" in caplog.text
        with pytest.raises(BusError, match="1 frame handlers failed"):
            legs.check_health(math.inf)
        other.send(can.Message(arbitration_id=cp.encoder_tpdo_id(0), is_extended_id=False,
                               data=cp.encode_encoder_tpdo(12.5, 1)))
        assert wait_for(lambda: legs.latest_readings().readings_mm[0] == 12.5)  # still receiving
        assert legs.health().receiver_alive


def test_a_dead_receive_thread_is_reported_not_silent(caplog: pytest.LogCaptureFixture) -> None:
    bus = DyingVirtualBus(channel="rel-dying")
    try:
        legs = LegNetwork(bus, use_canopen_nodes=False, poll_s=0.01).start()
        legs.check_health(math.inf)
        with caplog.at_level(logging.ERROR, logger="drivers.can.bus_network"):
            bus.die = True
            assert wait_for(lambda: not legs.health().receiver_alive)
        assert "receive thread died" in caplog.text and "SystemExit" in caplog.text
        with pytest.raises(BusError, match=r"receive thread is not running.*SystemExit"):
            legs.check_health(math.inf)
        assert any("not running" in p for p in legs.health().problems(math.inf))
        legs.close()
    finally:
        bus.shutdown()


def test_receive_failures_of_an_unplugged_adapter_raise_bus_error() -> None:
    import tty

    from drivers.can.slcan import FastSlcanBus

    master, slave = os.openpty()
    tty.setraw(slave)
    bus = FastSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    try:
        legs = LegNetwork(bus, use_canopen_nodes=False, poll_s=0.01).start()
        os.close(master)  # unplugged
        os.close(slave)
        assert wait_for(lambda: legs.health().receive_errors > 0)
        with pytest.raises(BusError, match="receiving from the CAN interface failed"):
            legs.check_health(math.inf)
        assert legs.health().receiver_alive
        legs.close()
    finally:
        try:
            bus.shutdown()
        except (can.CanError, OSError):
            bus._is_shutdown = True
