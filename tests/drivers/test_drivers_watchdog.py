"""The drives' own watchdog: the controller heartbeat (0x77F), the drives' consumer (0x1016) and its SDO setup.

A CiA 408 drive that loses the master's heartbeat faults (EMCY 0x8130, life guard or heartbeat error) through
FAULT_REACTION to FAULT_DISABLED: valves fail-safe, the legs locked where they were; a fault reset brings it
back.

First the emulated drive on an explicit clock (no threads, no wall-clock bound), then the driver API on every
rig transport (virtual bus, slcan over a pty to a separate sim process; SocketCAN's own tests are tests/socketcan/).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

import kinematics
from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.errors import ConfigMismatch
from sim_backend.nodes import Frame, LegNodes
from sim_backend.plant import Plant
from tests.transports import Rig

LIVE_S = 5.0  # how long a wait that must succeed may take: a liveness bound, not a timing figure
MS = 1_000_000  # ns


class Clock:
    """A hand-driven time.monotonic_ns()."""

    def __init__(self) -> None:
        self.ns = 1_000 * MS

    def __call__(self) -> int:
        return self.ns


@pytest.fixture
def sim() -> tuple[LegNodes, Clock, list[Frame]]:
    """Twelve emulated nodes on an explicit clock, OPERATIONAL, drive watchdogs at 100 ms on node 0x7F."""
    clock, sent = Clock(), list[Frame]()
    plant = Plant(kinematics.load_geometry(kinematics.default_geometry_path()), seed=3, now_ns=clock.ns)
    nodes = LegNodes(plant, sent.extend, clock=clock)
    nodes.boot()
    nodes.deliver([(cp.NMT_ID, cp.encode_nmt(cp.NMTCommand.START))])
    for drive in nodes.drives:
        drive.node.sdo.download(cp.OD_CONSUMER_HEARTBEAT, 1,
                                struct.pack("<I", cp.encode_consumer_heartbeat(cp.CONTROLLER_NODE_ID, 100)))
    return nodes, clock, sent


def beat(nodes: LegNodes) -> None:
    """One controller heartbeat reaches the drives."""
    nodes.deliver([(cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID, bytes([cp.NMTState.OPERATIONAL]))])


def run(nodes: LegNodes, clock: Clock, ms: int, heartbeat_every_ms: int | None) -> None:
    """Let `ms` pass in 5 ms ticks (the simulator's timer), with or without the controller heartbeat."""
    for t in range(5, ms + 1, 5):
        clock.ns += 5 * MS
        if heartbeat_every_ms and t % heartbeat_every_ms == 0:
            beat(nodes)
        nodes.tick()


def rpdo(leg: int, control_word: int, setpoint_mm: float) -> Frame:
    """The shipped CiA 408 drive's RPDO1, by hand: 0x200 + id, control word U16, 0x6600:1 INT32 in µm."""
    return (0x211 + leg, control_word.to_bytes(2, "little") + round(setpoint_mm * 1000).to_bytes(4, "little",
                                                                                                 signed=True))


ACTIVE_WORD, FAULT_DISABLED_WORD = 0x000F, 0x0001  # R|M|H|D; the status pattern of FAULT_DISABLED


def test_the_drive_faults_fail_safe_when_the_heartbeat_stops(sim: tuple[LegNodes, Clock, list[Frame]]) -> None:
    nodes, clock, sent = sim
    plant = nodes.plant
    beat(nodes)
    start = list(plant.position)
    nodes.deliver([rpdo(leg, ACTIVE_WORD, start[leg] + 300.0) for leg in range(cp.LEGS)])
    run(nodes, clock, 300, heartbeat_every_ms=50)  # 3 consumer times: the heartbeat keeps it ACTIVE
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)
    moving = [p - s for p, s in zip(plant.position, start, strict=True)]
    assert all(0 < m < 300.0 for m in moving), moving  # under way to a far set-point
    sent.clear()
    run(nodes, clock, 100, heartbeat_every_ms=None)  # the consumer time itself: not yet
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)
    run(nodes, clock, 10, heartbeat_every_ms=None)  # just over it: fault reaction, then fail-safe
    assert all(d.state == DeviceState.FAULT_DISABLED and d.error_code == 0x8130 for d in nodes.drives)
    emcy = {can_id: data for can_id, data in sent if 0x80 < can_id < 0x100}
    assert emcy == {0x80 + nid: b"\x30\x81" + emcy[0x80 + nid][2:] for nid in cp.DRIVE_NODE_IDS}  # 0x8130 LE
    held = list(plant.position)
    run(nodes, clock, 300, heartbeat_every_ms=50)  # the heartbeat is back: the fault stays
    assert plant.position == held  # valves fail-safe: the legs are locked where they were
    assert all(nodes.drive_logic.status_word(d) & 0x0F == FAULT_DISABLED_WORD for d in nodes.drives)
    nodes.deliver([rpdo(0, ACTIVE_WORD, start[0])])  # no rising edge of R: still the fault
    assert nodes.drives[0].state == DeviceState.FAULT_DISABLED
    nodes.deliver([rpdo(leg, 0x0001, held[leg]) for leg in range(cp.LEGS)])  # the fault's pattern ...
    nodes.deliver([rpdo(leg, 0x0009, held[leg]) for leg in range(cp.LEGS)])  # ... then with R: reset
    assert all(d.state == DeviceState.DISABLED and d.error_code == 0 for d in nodes.drives)
    nodes.deliver([rpdo(leg, ACTIVE_WORD, held[leg]) for leg in range(cp.LEGS)])
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)  # commanded again


def test_a_pause_of_the_simulator_itself_is_not_the_masters_silence(sim: tuple[LegNodes, Clock, list[Frame]]) -> None:
    nodes, clock, _ = sim
    beat(nodes)
    nodes.deliver([rpdo(leg, ACTIVE_WORD, nodes.plant.position[leg]) for leg in range(cp.LEGS)])
    run(nodes, clock, 50, heartbeat_every_ms=None)
    clock.ns += 1_000 * MS  # no tick for a second: the simulator was held up with the host (GC, a VM's pause)
    nodes.tick()
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)
    run(nodes, clock, 45, heartbeat_every_ms=None)  # 50 + 45 ms of silence while it ran: under the 100 ms
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)
    run(nodes, clock, 15, heartbeat_every_ms=None)  # over it (and the fault reaction): the master's own silence faults
    assert all(d.state == DeviceState.FAULT_DISABLED and d.error_code == 0x8130 for d in nodes.drives)


def test_no_watchdog_before_the_first_heartbeat_nor_after_a_reset(sim: tuple[LegNodes, Clock, list[Frame]]) -> None:
    nodes, clock, _ = sim
    nodes.deliver([rpdo(leg, ACTIVE_WORD, nodes.plant.position[leg]) for leg in range(cp.LEGS)])
    run(nodes, clock, 500, heartbeat_every_ms=None)  # CiA 301: monitoring starts with the first heartbeat
    assert all(d.state == DeviceState.ACTIVE for d in nodes.drives)
    nodes.deliver([(cp.NMT_ID, cp.encode_nmt(cp.NMTCommand.RESET_NODE))])  # 0x1016 back to its default: off
    assert all(d.heartbeat_ms == 0 and d.state == DeviceState.INIT for d in nodes.drives)
    value = nodes.nodes[0x11].sdo.upload(cp.OD_CONSUMER_HEARTBEAT, 1)
    assert struct.unpack("<I", value)[0] == 0


# --- the driver API on every transport ------------------------------------------------------------------


@pytest.fixture
def legs(rig: Rig) -> Iterator[LegNetwork]:
    """A LegNetwork on a fresh bus, nodes reset (watchdogs off), configured by the start-up, all OPERATIONAL."""
    rig.call("clear_faults")
    with rig.open_bus() as bus, LegNetwork(bus) as net:
        net.reset_nodes()
        net.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, LIVE_S)
        net.check_devices()
        net.start_nodes()
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        yield net
        net.disable()


def test_configure_reads_back_and_refuses_a_mismatch(legs: LegNetwork, monkeypatch: pytest.MonkeyPatch) -> None:
    legs.configure_drive_watchdog(250)
    expected = (cp.CONTROLLER_NODE_ID << 16) | 250
    for nid in cp.DRIVE_NODE_IDS:
        assert struct.unpack("<I", legs.sdo_read(nid, cp.OD_CONSUMER_HEARTBEAT, 1))[0] == expected
    real = legs.management.sdo_read

    def keeps_its_old_value(node_id: int, index: int, subindex: int = 0) -> bytes:
        raw = real(node_id, index, subindex)
        return struct.pack("<I", 100) if node_id == 0x13 else raw

    monkeypatch.setattr(legs.management, "sdo_read", keeps_its_old_value)
    with pytest.raises(ConfigMismatch, match=r"node 0x13 object 0x1016:1") as err:
        legs.configure_drive_watchdog(300)
    assert (err.value.node_id, err.value.index, err.value.subindex) == (0x13, 0x1016, 1)
    assert (err.value.expected, err.value.found) == ((cp.CONTROLLER_NODE_ID << 16) | 300, 100)
    with pytest.raises(ValueError, match=r"0\.\.65535"):
        legs.configure_drive_watchdog(70_000)


def drive_states_after_syncs(legs: LegNetwork, wanted: DeviceState) -> list[DeviceState | None]:
    """SYNCs (the status TPDO goes out on every 10th) until all six report `wanted`, or LIVE_S."""
    deadline = time.monotonic() + LIVE_S
    while time.monotonic() < deadline and legs.drive_states() != [wanted] * cp.LEGS:
        legs.sync_and_wait(timeout_s=LIVE_S)
    return legs.drive_states()


def test_the_watchdog_stops_the_drives_when_the_controller_falls_silent(rig: Rig, legs: LegNetwork) -> None:
    legs.configure_drive_watchdog(400)
    legs.start_heartbeat(0.05)
    start = legs.sync_and_wait(timeout_s=LIVE_S).readings_mm
    legs.enable()
    time.sleep(1.0)  # 2.5 consumer times with the heartbeat running: nothing happens
    assert drive_states_after_syncs(legs, DeviceState.ACTIVE) == [DeviceState.ACTIVE] * 6
    assert legs.watchdog_tripped() == []
    target = start + 450.0  # 0.75 s away at the legs' 600 mm/s: still under way when the watchdog fires
    legs.send_setpoints(target)
    legs.stop_heartbeat()  # the controller falls silent (and sends nothing else)
    time.sleep(0.6)  # the consumer time, 400 ms, and more
    assert drive_states_after_syncs(legs, DeviceState.FAULT_DISABLED) == [DeviceState.FAULT_DISABLED] * 6
    assert legs.watchdog_tripped() == [1, 2, 3, 4, 5, 6]  # EMCY 0x8130 from each
    held = legs.sync_and_wait(timeout_s=LIVE_S).readings_mm
    time.sleep(0.2)
    np.testing.assert_allclose(legs.sync_and_wait(timeout_s=LIVE_S).readings_mm, held, atol=0.01)  # locked
    assert np.all(held > start + 10.0) and np.all(held < target - 50.0)  # where they were, not the set-point
    legs.start_heartbeat(0.05)
    time.sleep(0.2)  # the heartbeat is back: the fault stays until reset
    assert drive_states_after_syncs(legs, DeviceState.FAULT_DISABLED) == [DeviceState.FAULT_DISABLED] * 6
    legs.reset_faults()
    legs.enable()
    assert drive_states_after_syncs(legs, DeviceState.ACTIVE) == [DeviceState.ACTIVE] * 6
    assert legs.watchdog_tripped() == []


def test_the_controller_heartbeat_on_the_wire() -> None:
    with can.Bus(interface="virtual", channel="watchdog-wire") as host, \
            can.Bus(interface="virtual", channel="watchdog-wire") as drive:
        with LegNetwork(host, use_canopen_nodes=False) as net:
            net.start_heartbeat(0.01)
            net.start_heartbeat(0.01)  # idempotent: one thread
            beats = [drive.recv(LIVE_S) for _ in range(3)]
        assert all(m is not None and m.arbitration_id == 0x77F and bytes(m.data) == b"\x05" for m in beats)
        for _ in range(50):  # what was on its way when close() stopped the thread
            if drive.recv(0.05) is None:
                break
        assert drive.recv(0.1) is None  # close() stopped it
        with pytest.raises(ValueError, match="period"):
            LegNetwork(host, use_canopen_nodes=False).start_heartbeat(0.0)
