"""The frames of the loop's cycle itself: the controller heartbeat at its period by the cycle's clock, with the SYNC,
and none while the loop stalls (the drives' watchdog fires, the cycle recovers them off its thread); the RPDOs in IDLE."""

from __future__ import annotations

import itertools
import struct
import threading
import time
from typing import Any

import can
import canopen

from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.canopen.legs import LegNetwork
from hil.loop.controller import Controller, ControllerConfig, State
from hil.loop.cycle import CycleController
from hil.session import CONTROLLER_HEARTBEAT_S, DRIVE_WATCHDOG_MS
from tests.hil.test_hil_cycle import GEOMETRY, PERIOD_NS, Stepper, cycle_rig, enabled
from tests.transports import VirtualRig

__all__ = ["cycle_rig"]  # the fixture, used by name
BEAT_CYCLES = round(CONTROLLER_HEARTBEAT_S * 1e9 / PERIOD_NS)  # 40 cycles at 400 Hz


class Events:
    """A log that keeps the events (what the recorder needs of a log)."""

    error = None

    def __init__(self) -> None:
        self.events: list[str] = []

    def log(self, topic: str, payload: dict[str, Any], log_time_ns: int | None = None, wait_s: float = 0.0) -> bool:
        return True

    def event(self, message: str, level: int = 0, time_ns: int | None = None) -> bool:
        self.events.append(message)
        return True

    def cycle_ended(self) -> None:
        pass


class SentFrames:
    """Every frame the host sends, with the stepper's cycle time at that moment."""

    def __init__(self, legs: LegNetwork, stepper: Stepper) -> None:
        self.frames: list[tuple[int, int, bytes, str]] = []  # (cycle time ns, CAN id, data, sending thread)
        legs.add_frame_tap(lambda direction, can_id, data, t_ns: self.frames.append(
            (stepper.now_ns, can_id, data, threading.current_thread().name)) if direction == "tx" else None)

    def beats(self) -> list[tuple[int, int, bytes, str]]:
        return [f for f in self.frames if f[1] == cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID]


def observer(rig: VirtualRig) -> tuple[canopen.Network, canopen.RemoteNode]:
    """python canopen on the rig's virtual bus, watching the master (node 0x7F) as any CANopen peer would."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=rig.endpoints["can_channel"])
    master = canopen.RemoteNode(cp.CONTROLLER_NODE_ID, canopen.ObjectDictionary())
    network.add_node(master)
    return network, master


def test_the_cycle_beats_once_a_period_by_its_clock_and_once_after_a_stall() -> None:
    core = CycleController(_HeartbeatOnly(), GEOMETRY)  # type: ignore[arg-type]
    assert core._heartbeat(1_000) == ((0x77F, b"\x05"),)
    assert core._heartbeat(1_000 + 99_999_999) == ()  # within the period
    assert core._heartbeat(1_000 + 100_000_000) == ((0x77F, b"\x05"),)
    assert core._heartbeat(1_000 + 900_000_000) == ((0x77F, b"\x05"),)  # after a stall: one beat, no burst
    assert core._heartbeat(1_000 + 900_000_001) == ()


class _HeartbeatOnly:
    """The leg network's heartbeat hand-over alone: a thread beat 0x77F at 0.1 s until the loop takes it."""

    given_back = 0

    def take_heartbeat(self) -> tuple[int, bytes, float]:
        return 0x77F, bytes([0x05]), 0.1

    def give_back_heartbeat(self) -> None:
        self.given_back += 1


def test_the_cycle_sends_the_heartbeat_at_its_period_and_a_stalled_loop_lets_the_watchdog_fire(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    network, master = observer(rig)
    try:
        master.nmt.wait_for_heartbeat(1.0)  # the start-up's thread beats before the loop runs
        assert master.nmt.state == "OPERATIONAL"
        log = Events()
        stepper = enabled(legs, log=log)
        sent = SentFrames(legs, stepper)
        time.sleep(0.05)  # what was on its way to the peer before
        seen: list[int] = []
        master.nmt.add_heartbeat_callback(seen.append)
        with can.Bus(interface="virtual", channel=rig.endpoints["can_channel"]) as wire:
            stepper.step(4 * BEAT_CYCLES)
            received = [m for m in iter(lambda: wire.recv(0.0), None) if m.arbitration_id == 0x77F]
        # CiA 301 heartbeat: COB-ID 0x700 + node id (0x7F), 11-bit, a data frame of one byte, the NMT state 0x05
        assert [(m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data)) for m in received] == \
            [(False, False, 1, b"\x05")] * 4
        beats = sent.beats()
        assert len(beats) == 4 and {(f[1], f[2]) for f in beats} == {(0x77F, b"\x05")}
        assert {b[0] - a[0] for a, b in itertools.pairwise(beats)} == {BEAT_CYCLES * PERIOD_NS}  # by the cycle's clock
        ids = [f[1] for f in sent.frames]
        assert ids.count(cp.SYNC_ID) == 4 * BEAT_CYCLES  # one SYNC a cycle, ...
        assert all(ids[k - 1] == cp.SYNC_ID for k, i in enumerate(ids) if i == 0x77F)  # the beat right behind one
        assert {f[3] for f in beats} == {threading.current_thread().name}  # sent by the thread that steps the cycle
        deadline = time.monotonic() + 1.0  # the outside peer sees the cycle's beats as the master's heartbeat
        while len(seen) < len(beats) and time.monotonic() < deadline:
            time.sleep(0.001)
        assert seen == [0x05] * len(beats) and master.nmt.state == "OPERATIONAL"

        before = len(sent.frames)
        time.sleep(DRIVE_WATCHDOG_MS / 1000 * 1.6)  # the loop stalls: no cycle, no SYNC, no heartbeat
        assert sent.frames[before:] == []  # not one frame: the start-up's thread no longer beats either
        assert len(seen) == len(beats)  # and the outside peer heard none
        for nid in legs.drive_ids:  # each drive's own watchdog fired: heartbeat error, CiA 301
            assert legs.sdo_read(nid, 0x604E) == cp.EMCY_HEARTBEAT_CONSUMER.to_bytes(2, "little")

        after = len(sent.frames)
        core = stepper.core
        stepper.step(gap_ns=round(DRIVE_WATCHDOG_MS * 1.6e6))  # the loop runs again
        for _ in range(2000):
            if legs.drive_states() == [DeviceState.ACTIVE] * 6 and core._resync_cycle is None:
                break
            stepper.step()
        assert core.state == State.ENABLED and not core.fault_reason, core.fault_reason
        assert legs.drive_states() == [DeviceState.ACTIVE] * 6 and legs.watchdog_tripped() == []
        assert any("stopped on their watchdog during the stall" in e for e in log.events), log.events
        sdo = {f[3] for f in sent.frames[after:] if cp.SDO_RX_BASE < f[1] < cp.SDO_RX_BASE + 0x80}
        assert sdo == {"stewart-drive-recovery"}  # the reset and enable by SDO: none on the loop's thread
        assert {f[3] for f in sent.beats()} == {threading.current_thread().name}  # the beats still from the cycle
    finally:
        network.disconnect()


def test_the_heartbeat_goes_back_to_the_thread_when_the_loop_ends(cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    network, master = observer(rig)
    try:
        with Controller(legs, GEOMETRY, None, ControllerConfig()) as controller:
            controller.wait_for_readings()
            assert legs.management._beat is None  # the loop has it: no thread beats
            master.nmt.wait_for_heartbeat(1.0)
        assert legs.management._beat is not None and legs.management._beat.is_alive()
        time.sleep(DRIVE_WATCHDOG_MS / 1000 * 1.6)  # no loop: the thread beats, the drives keep still
        master.nmt.wait_for_heartbeat(1.0)
        assert all(legs.sdo_read(nid, 0x604E) == b"\x00\x00" for nid in legs.drive_ids)
    finally:
        network.disconnect()


def test_an_idle_loop_sends_the_drives_rpdos_as_last_sent_and_none_to_drives_it_never_commanded(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    _rig, legs = cycle_rig
    core = CycleController(legs, GEOMETRY, None, ControllerConfig())
    core.prepare()
    stepper = Stepper(core, legs)
    sent = SentFrames(legs, stepper)
    rpdos = {cp.RPDO1_BASE + nid for nid in legs.drive_ids}
    stepper.step(5)  # IDLE, the drives never commanded by this session: no RPDO
    assert core.state == State.IDLE and not [f for f in sent.frames if f[1] in rpdos]
    legs.enable()
    core.take_over()
    stepper.step(20)
    core.stop("operator's stop", fault=False)  # HOLD at the last set-point, state IDLE
    assert core.state == State.IDLE
    last = legs.drives.current_setpoints()
    before = len(sent.frames)
    stepper.step(10)
    idle = [f for f in sent.frames[before:] if f[1] in rpdos]
    assert len(idle) == 10 * 6 and {f[3] for f in idle} == {threading.current_thread().name}  # every cycle
    # RPDO1 of the shipped drive, by hand: control word 0x6040 = R|H|D (HOLD), then 0x6600:1 INT32 in µm
    expected = {cp.RPDO1_BASE + nid: struct.pack("<Hi", 0x000B, round(mm * 1000))
                for nid, mm in zip(legs.drive_ids, last, strict=True)}
    assert all(f[2] == expected[f[1]] for f in idle)
    assert legs.drive_states() == [DeviceState.HOLD] * 6
