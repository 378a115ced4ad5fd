"""A rig of two buses (configs/rig-two-buses.toml: legs 1-3 on bus a, 4-6 on bus b) on the in-process simulator,
a python-can virtual channel per bus, driven cycle by cycle by the controller. What each bus carries is read by
a plain python-can Bus on each channel, not through our own code; the slcan campaign is at the end (slow tier)."""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.can.slcan import FastSlcanBus
from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.rig import load_rig
from hil.demo import calibration_poses
from hil.log import format as fmt
from hil.loop.controller import ControllerConfig, State
from hil.run import write_default_poses
from hil.session import Endpoints, SessionError, open_legs, resolve_can
from kinematics import load_geometry
from sim_backend.plant import PlantConfig
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, stewart
from tests.hil.test_hil_cycle import enabled
from tests.transports import CMM_TIME_S, InProcessRig

TWO_BUSES = REPO_ROOT / "configs" / "rig-two-buses.toml"
BUS_NODES = {"a": {0x01, 0x02, 0x03, 0x11, 0x12, 0x13}, "b": {0x04, 0x05, 0x06, 0x14, 0x15, 0x16}}
BROADCAST = {cp.NMT_ID, cp.SYNC_ID, cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID}


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame a virtual bus holds now (a frame sent on the channel is in its queue when send returns)."""
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


def collect(bus: can.BusABC, window_s: float = 0.5) -> list[can.Message]:
    """The frames a bus receives within the next `window_s` s (slcan: the simulator writes them from its thread)."""
    out = []
    deadline = time.monotonic() + window_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None:
            out.append(msg)
    return out


@pytest.fixture
def two_bus_rig() -> Iterator[tuple[InProcessRig, LegNetwork, dict[str, can.BusABC]]]:
    """The simulator serving the two-bus rig, a witness Bus on each bus's channel, and the leg network started."""
    rig = InProcessRig(SimConfig(transport="virtual", channel="two-bus-rig", seed=7, rig_path=str(TWO_BUSES),
                                 plant=PlantConfig(cmm_time_s=CMM_TIME_S)))
    witness: dict[str, can.BusABC] = {}
    try:
        assert [(b["bus"], b["can_channel"]) for b in rig.endpoints["buses"]] == [
            ("a", "two-bus-rig-a"), ("b", "two-bus-rig-b")]
        witness = {b["bus"]: can.Bus(interface="virtual", channel=b["can_channel"]) for b in rig.endpoints["buses"]}
        endpoints = dataclasses.replace(Endpoints.from_json(rig.endpoints), rig=str(TWO_BUSES))
        assert endpoints.can_channel == "two-bus-rig-a,two-bus-rig-b"
        with open_legs(endpoints) as (_bus, legs):
            legs.reset_faults()
            # stepped by hand, the cycle's clock lags the wall clock on a slow machine, its heartbeat comes late
            # by the wall's and the drives' watchdog rightly trips (a drive of bus a faulted once in CI): not what
            # these tests are about (the loop's heartbeat: tests/reliability/test_reliability_loop_frames.py)
            legs.configure_drive_watchdog(0)
            yield rig, legs, witness
    finally:
        for bus in witness.values():
            bus.shutdown()
        rig.close()


def test_the_run_opens_one_channel_per_bus_in_the_rig_order_or_one_for_all(tmp_path: Path) -> None:
    rig = load_rig(TWO_BUSES)
    two = Endpoints("socketcan,pcan", "can0, PCAN_USBBUS1", 500_000, "", rig=str(TWO_BUSES))
    assert two.channels(rig) == [("a", "socketcan", "can0", 500_000), ("b", "pcan", "PCAN_USBBUS1", 500_000)]
    assert Endpoints("socketcan", "can0", 1_000_000, "").channels(rig) == [("a+b", "socketcan", "can0", 1_000_000)]
    assert Endpoints("socketcan", "can0", 1_000_000, "").channels(None) == [("a", "socketcan", "can0", 1_000_000)]
    with pytest.raises(SessionError, match=r"^3 CAN channels \(can0,can1,can2\) and 1 interfaces \(socketcan\) for a "
                                           r"rig of 2 buses \(a, b\)\. Fix: give one channel per bus"):
        Endpoints("socketcan", "can0,can1,can2", 1_000_000, "").channels(rig)
    # the rig file may name each bus's interface and channel; the command line's win
    text = TWO_BUSES.read_text().replace('# interface = "socketcan"\n# channel = "can0"',
                                         'interface = "virtual"\nchannel = "x0"', 1)
    path = tmp_path / "reach.toml"
    path.write_text(text.replace('# interface = "socketcan"\n# channel = "can1"', 'interface = "virtual"\nchannel = "x1"'))
    assert resolve_can(None, None, str(path)) == ("virtual,virtual", "x0,x1")
    assert resolve_can("slcan", None, str(path)) == ("slcan", "x0,x1")
    assert resolve_can(None, None, str(TWO_BUSES)) == (None, None)  # the shipped example leaves them commented
    assert resolve_can(None, "can0", None) == (None, "can0")


def test_a_channel_that_does_not_open_names_its_bus_and_the_other_bus_is_shut() -> None:
    endpoints = Endpoints("virtual,no-such-interface", "two-open-a,two-open-b", 1_000_000, "", rig=str(TWO_BUSES))
    with pytest.raises(SessionError, match=r"^cannot open CAN interface 'no-such-interface' channel 'two-open-b' "
                                           r"\(bus b of the rig\): .*Fix: check --can-interface/--can-channel"), \
            open_legs(endpoints):
        pass


def test_the_simulator_serves_each_bus_on_its_own_pty_and_its_nodes_hear_only_their_bus() -> None:
    """Two ptys (slcan); an NMT start to all nodes on bus a starts bus a's nodes only, and a SYNC on each bus is
    answered by the operational encoders of that bus: legs 1-3 on a, none on b (still PRE-OPERATIONAL)."""
    with Simulator(SimConfig(transport="slcan", seed=7, rig_path=str(TWO_BUSES))) as sim:
        ports = {b["bus"]: b["can_channel"] for b in sim.endpoints()["buses"]}
        assert sorted(ports) == ["a", "b"] and ports["a"] != ports["b"]
        assert sim.endpoints()["can_channel"] == f"{ports['a']},{ports['b']}"
        buses = {name: FastSlcanBus(channel=port, bitrate=1_000_000, sleep_after_open=0)
                 for name, port in ports.items()}
        try:
            buses["a"].send(can.Message(arbitration_id=cp.NMT_ID, data=[cp.NMTCommand.START, 0], is_extended_id=False))
            operational = {cp.HEARTBEAT_BASE + nid for nid in BUS_NODES["a"]}
            while operational:  # each node of bus a beats OPERATIONAL (the sim's heartbeats: 100 ms)
                msg = buses["a"].recv(2.0)
                assert msg is not None, f"no OPERATIONAL heartbeat from {sorted(operational)}"
                if bytes(msg.data) == bytes([cp.NMTState.OPERATIONAL]):
                    operational.discard(msg.arbitration_id)
            for bus in buses.values():
                bus.send(can.Message(arbitration_id=cp.SYNC_ID, data=b"", is_extended_id=False))
            seen = {name: collect(bus, 0.3) for name, bus in buses.items()}
        finally:
            for bus in buses.values():
                bus.shutdown()
    assert sorted(m.arbitration_id for m in seen["a"] if cp.TPDO1_BASE < m.arbitration_id < 0x200) == [
        cp.TPDO1_BASE + nid for nid in (1, 2, 3)]
    assert not [m for m in seen["b"] if cp.TPDO1_BASE < m.arbitration_id < 0x200]  # bus b's nodes did not start
    for name, frames in seen.items():
        assert {m.arbitration_id & 0x7F for m in frames} <= BUS_NODES[name]
    assert all(bytes(m.data) == bytes([cp.NMTState.PRE_OPERATIONAL]) for m in seen["b"]
               if m.arbitration_id >= cp.HEARTBEAT_BASE)


def test_each_bus_carries_only_its_nodes_frames_and_sync_nmt_heartbeat(
        two_bus_rig: tuple[InProcessRig, LegNetwork, dict[str, can.BusABC]]) -> None:
    _, legs, witness = two_bus_rig
    stepper = enabled(legs)
    stepper.step(25)  # the drives' status comes every 10th SYNC
    assert stepper.answers_arrived()
    seen = {name: drain(bus) for name, bus in witness.items()}
    for name, nodes in BUS_NODES.items():
        ids = {m.arbitration_id for m in seen[name]}
        assert ids >= BROADCAST, name  # SYNC, NMT and the controller's heartbeat on every bus
        assert {can_id & 0x7F for can_id in ids - BROADCAST} == nodes, name  # every node of this bus, no other
        for nid in nodes:  # each node: its heartbeat, its start-up's SDO both ways, its TPDO (position, status)
            assert {cp.HEARTBEAT_BASE + nid, cp.SDO_RX_BASE + nid, cp.SDO_TX_BASE + nid, cp.TPDO1_BASE + nid} <= ids
        assert {cp.RPDO1_BASE + nid for nid in nodes if nid > 0x10} <= ids  # its drives' set-points
    nmt = {name: [bytes(m.data) for m in seen[name] if m.arbitration_id == cp.NMT_ID] for name in seen}
    assert nmt["a"] and nmt["a"] == nmt["b"]  # every NMT command on both buses, in the same order


def test_the_sync_goes_out_on_both_buses_in_the_same_cycle_and_each_bus_answers_its_own(
        two_bus_rig: tuple[InProcessRig, LegNetwork, dict[str, can.BusABC]]) -> None:
    _, legs, witness = two_bus_rig
    stepper = enabled(legs)
    for bus in witness.values():
        drain(bus)
    cycles = 12
    stepper.step(cycles)
    assert stepper.answers_arrived()
    seen = {name: drain(bus) for name, bus in witness.items()}
    syncs = {name: [m.timestamp for m in frames if m.arbitration_id == cp.SYNC_ID] for name, frames in seen.items()}
    assert len(syncs["a"]) == len(syncs["b"]) == cycles
    for k in range(cycles):  # the k-th SYNC of bus b goes out after the k-th of bus a, before its next
        assert syncs["a"][k] <= syncs["b"][k] and (k + 1 == cycles or syncs["b"][k] <= syncs["a"][k + 1])
    for name, nodes in BUS_NODES.items():
        encoders = sorted(cp.TPDO1_BASE + nid for nid in nodes if nid < 0x10)
        marks = [k for k, m in enumerate(seen[name]) if m.arbitration_id == cp.SYNC_ID]
        for start, end in itertools.pairwise(marks):  # between two SYNCs: this bus's three answers
            answers = sorted(m.arbitration_id for m in seen[name][start:end] if 0x181 <= m.arbitration_id <= 0x186)
            assert answers == encoders, (name, start)


def test_a_silent_bus_b_stops_the_controller_with_a_reason_that_names_bus_b(
        two_bus_rig: tuple[InProcessRig, LegNetwork, dict[str, can.BusABC]]) -> None:
    rig, legs, _ = two_bus_rig
    stepper = enabled(legs, dataclasses.replace(ControllerConfig(), all_stale_timeout_s=0.25))  # 100 cycles
    stepper.step(5)
    core = stepper.core
    assert stepper.answers_arrived()
    stepper.silent = {4, 5, 6}
    rig.call("disconnect_bus", "b")  # bus b's adapter unplugged: nothing passes either way
    stepper.until(State.FAULT, most=2000)
    reason = core.fault_reason
    assert reason is not None and "bus a" not in reason and not core.host_fault, reason
    # ridden through as a silence of bus b's link first (as six silent encoders are on one bus), then a fault
    assert reason.startswith("stale encoder data from every encoder of bus b for 100 cycles while the loop was on "
                             "time: "), reason
    assert core.stalls >= 1
    assert all(link.alive for link in legs.health().links)  # the receive threads live: it is the bus that is silent


def test_one_silent_encoder_of_bus_b_is_a_device_fault_after_k_cycles_as_on_one_bus(
        two_bus_rig: tuple[InProcessRig, LegNetwork, dict[str, can.BusABC]]) -> None:
    rig, legs, _ = two_bus_rig
    stepper = enabled(legs)
    stepper.step(3)
    assert stepper.answers_arrived()  # the simulator has answered the last SYNC: leg 5 falls silent from the next
    rig.call("drop_encoder", 5)
    stepper.silent = {5}  # legs 4 and 6 answer: bus b's link works
    stepper.until(State.FAULT, most=50)
    reason = stepper.core.fault_reason
    assert reason is not None and reason.startswith("stale encoder data for 5 cycles: ") and "leg 5 on bus b" in reason


def test_a_two_bus_campaign_at_1_khz_over_slcan_logs_the_load_of_both_buses(tmp_path: Path) -> None:
    """`stewart run --sim --rig TWO_BUSES --rate 1000`: the sim process serves each bus on its own pty, the run
    opens a python-can Bus on each; 75.4 % per bus at 1 kHz (docs/can-protocol.md), so --bus-budget 80."""
    poses = tmp_path / "poses.csv"
    write_default_poses(poses, calibration_poses(load_geometry(DEFAULT_GEOMETRY), 12, seed=4)[:3])
    log = tmp_path / "run.mcap"
    result = stewart("run", "--sim", "--rig", str(TWO_BUSES), "--rate", "1000", "--bus-budget", "80",
                     "--poses", str(poses), "-o", str(log), "--realtime", "0", "--no-progress", timeout=600)
    assert result.returncode == 0, result.stderr
    assert "bus a (1000 kbit/s, legs 1, 2, 3): 75.4 % worst case" in result.stdout
    assert "bus b (1000 kbit/s, legs 4, 5, 6): 75.4 % worst case" in result.stdout
    contents = fmt.read_log(log, [fmt.TOPIC_BUS_LOAD, fmt.TOPIC_SAMPLES])
    assert len(contents.topic(fmt.TOPIC_SAMPLES)) == 3
    messages = contents.topic(fmt.TOPIC_BUS_LOAD)
    assert messages
    for message in messages:
        assert [(b["bus"], round(b["computed_pct"], 1)) for b in message.payload["buses"]] == [("a", 75.4), ("b", 75.4)]
    busiest = [max(m.payload["buses"][k]["measured_pct"] for m in messages) for k in range(2)]
    # each bus's own tap: its SYNC and RPDOs out, its three encoders' answers in; never over the computed (a
    # frame counted on both buses would be), and well above nothing (the loop's missed deadlines take from it)
    assert all(0.3 * 75.4 <= pct <= 1.05 * 75.4 for pct in busiest), busiest
    assert "bus a 75.4 % computed" in result.stdout and "bus b 75.4 % computed" in result.stdout
