"""The leg network over two python-can buses (legs 1-3 on bus a, 4-6 on bus b): where each frame goes, read by a
plain python-can Bus on each channel, and the faults of one bus, each named by its bus."""

from __future__ import annotations

import math
from collections.abc import Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.rig import Rig, load_rig
from drivers.errors import BusError, StaleReadingError
from tests.helpers import REPO_ROOT, wait_for

TWO_BUSES = REPO_ROOT / "configs" / "rig-two-buses.toml"
BUS_NODES = {"a": {0x01, 0x02, 0x03, 0x11, 0x12, 0x13}, "b": {0x04, 0x05, 0x06, 0x14, 0x15, 0x16}}


class DyingVirtualBus(VirtualBus):
    """A virtual bus whose recv raises SystemExit once `die` is set (the receive thread's death), or
    can.CanOperationError once `unplugged` is (an adapter pulled out: every receive fails)."""

    die = False
    unplugged = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.die:
            raise SystemExit("injected: receive thread killed")
        if self.unplugged:
            raise can.CanOperationError("injected: the adapter is gone")
        result: tuple[can.Message | None, bool] = super()._recv_internal(timeout)
        return result


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame a virtual bus holds now (a frame sent on the channel is in its queue when send returns)."""
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


@pytest.fixture
def two() -> Iterator[tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]]]:
    """A LegNetwork on two virtual channels (bus b's may die), and a plain witness Bus on each."""
    rig: Rig = load_rig(TWO_BUSES)
    host_a = can.Bus(interface="virtual", channel="two-a")
    host_b = DyingVirtualBus(channel="two-b")
    witness = {"a": can.Bus(interface="virtual", channel="two-a"), "b": can.Bus(interface="virtual", channel="two-b")}
    try:
        with LegNetwork([host_a, host_b], rig=rig, use_canopen_nodes=False, poll_s=0.01) as legs:
            yield legs, host_b, witness
    finally:
        for bus in (host_a, host_b, *witness.values()):
            bus.shutdown()


def test_a_nodes_frames_go_on_its_bus_and_sync_nmt_heartbeat_on_both(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]]) -> None:
    legs, _, witness = two
    assert legs.names == ("a", "b") and [link.bus for link in legs.links] == list(legs.buses)
    legs.send_sync()
    legs.send_setpoints([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    legs.management.download_many([(nid, cp.OD_HEARTBEAT_TIME, 0, b"\x64\x00") for nid in (0x11, 0x14)], 0.05)
    legs.start_nodes()
    legs.start_heartbeat(1.0)
    legs.stop_heartbeat()  # one beat: the thread sends its first before it looks at the stop
    seen = {name: drain(bus) for name, bus in witness.items()}
    for name, nodes in BUS_NODES.items():
        frames = [(m.arbitration_id, bytes(m.data)) for m in seen[name]]
        ids = {can_id for can_id, _ in frames}
        assert (cp.SYNC_ID, b"") in frames and (cp.NMT_ID, bytes([cp.NMTCommand.START, 0])) in frames
        assert (cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID, bytes([cp.NMTState.OPERATIONAL])) in frames
        drives = sorted(n for n in nodes if n > 0x10)
        assert {cp.RPDO1_BASE + n for n in drives} <= ids  # this bus's drives' set-points ...
        rpdos = {can_id: data for can_id, data in frames if cp.RPDO1_BASE < can_id < cp.RPDO1_BASE + 0x80}
        assert sorted(rpdos) == [cp.RPDO1_BASE + n for n in drives]  # ... and only theirs
        assert [int.from_bytes(rpdos[cp.RPDO1_BASE + n][2:6], "little") for n in drives] == \
            [10_000 * (n - 0x10) for n in drives]  # leg k's set-point, 10k mm, in µm
        sdo = [can_id - cp.SDO_RX_BASE for can_id in ids if cp.SDO_RX_BASE <= can_id < cp.SDO_RX_BASE + 0x80]
        assert sdo == [min(drives)]  # the SDO to one drive of each bus, on its bus
        broadcast = {cp.SYNC_ID, cp.NMT_ID, cp.HEARTBEAT_BASE + cp.CONTROLLER_NODE_ID}
        assert {can_id & 0x7F for can_id in ids - broadcast} <= nodes


def test_the_loops_heartbeat_goes_behind_its_sync_on_both_buses(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]]) -> None:
    legs, _, witness = two
    legs.start_heartbeat(1.0)
    can_id, data, period = legs.take_heartbeat() or (0, b"", 0.0)  # the thread stops: the loop beats now
    assert (can_id, data, period) == (0x77F, b"\x05", 1.0) and legs.management._beat is None
    for bus in witness.values():
        drain(bus)  # the thread's first beat
    legs.send_sync([(can_id, data)])
    for bus in witness.values():  # CiA 301: SYNC 0x080 without data, then heartbeat 0x77F = 0x05 (operational)
        assert [(m.arbitration_id, bytes(m.data)) for m in drain(bus)] == [(0x080, b""), (0x77F, b"\x05")]


def test_a_send_that_fails_on_bus_b_names_it_and_bus_a_still_gets_its_frame(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]], monkeypatch: pytest.MonkeyPatch) -> None:
    legs, host_b, witness = two

    def refuse(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("injected: bus-off")

    monkeypatch.setattr(host_b, "send", refuse)
    with pytest.raises(can.CanOperationError, match=r"^CAN bus b: injected: bus-off"):
        legs.send_sync()
    assert [m.arbitration_id for m in drain(witness["a"])] == [cp.SYNC_ID]
    assert drain(witness["b"]) == []


def test_error_frames_on_bus_b_stop_with_a_line_that_names_bus_b(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]]) -> None:
    legs, _, witness = two
    legs.check_health(math.inf)
    witness["b"].send(can.Message(arbitration_id=0x20000040, is_error_frame=True, data=bytes(8)))  # bus-off
    assert wait_for(lambda: legs.health().error_frames == 1)
    with pytest.raises(BusError, match=r"^1 CAN error frames on bus b since the last check .* Fix: check the bus "
                                       r"termination, wiring, bit rate and bus load of bus b$"):
        legs.check_health(math.inf)
    assert [(link.name, link.error_frames) for link in legs.health().links] == [("a", 0), ("b", 1)]
    legs.check_health(math.inf)  # once


def test_an_unplugged_adapter_and_a_dead_receive_thread_of_bus_b_name_bus_b(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]], caplog: pytest.LogCaptureFixture) -> None:
    legs, host_b, _ = two
    host_b.unplugged = True
    assert wait_for(lambda: legs.health().receive_errors > 0)
    with pytest.raises(BusError, match=r"^receiving from the CAN interface of bus b failed \d+ times .*injected: the "
                                       r"adapter is gone.*Fix: check the adapter of bus b, its cable"):
        legs.check_health(math.inf)
    host_b.unplugged, host_b.die = False, True
    assert wait_for(lambda: not legs.receiver_ok())
    assert legs.links[0].receiver_ok()  # bus a's receive thread lives on
    with pytest.raises(BusError, match=r"^the CAN receive thread of bus b is not running \(SystemExit"):
        legs.check_health(math.inf)
    assert "the CAN receive thread of bus b is not running" in legs.health().problems(math.inf)


def test_stale_encoders_and_lost_heartbeats_of_bus_b_name_bus_b(
        two: tuple[LegNetwork, DyingVirtualBus, dict[str, can.BusABC]]) -> None:
    legs, _, _ = two
    since = legs.send_sync()
    for leg in range(3):  # bus a answers, bus b is silent
        legs.notify(cp.encoder_tpdo_id(leg), cp.encode_encoder_tpdo(100.0 + leg, 1), 0.0)
    with pytest.raises(StaleReadingError, match=r"leg 4: .*every encoder of bus b \(legs 4, 5, 6\) is stale: check "
                                                r"bus b") as error:
        legs.wait_fresh(since, 0.01)
    assert error.value.legs == (4, 5, 6) and error.value.silent_buses == ("b",)  # bus b's link, not three encoders
    legs.notify(cp.encoder_tpdo_id(4), cp.encode_encoder_tpdo(104.0, 1), 0.0)  # leg 5 answers now: two stale on b
    with pytest.raises(StaleReadingError, match=r"legs 4, 6 on bus b") as error:
        legs.wait_fresh(since, 0.01)
    assert error.value.silent_buses == ()  # leg 5 answers: bus b works, two encoders do not
    for nid in BUS_NODES["a"]:
        legs.notify(cp.HEARTBEAT_BASE + nid, bytes([cp.NMTState.OPERATIONAL]), 0.0)
    faults = [str(f) for f in legs.health().node_faults(1.0)]
    assert faults and all(", bus b): no heartbeat" in f for f in faults)
    assert len(faults) == len(BUS_NODES["b"])


def test_a_rig_of_two_buses_on_one_channel_shares_it_and_names_no_bus() -> None:
    with can.Bus(interface="virtual", channel="two-shared") as host, \
            can.Bus(interface="virtual", channel="two-shared") as witness, \
            LegNetwork(host, rig=load_rig(TWO_BUSES), use_canopen_nodes=False, poll_s=0.01) as legs:
        assert legs.names == ("a+b",)
        legs.send_setpoints([1.0] * 6)
        assert sorted(m.arbitration_id for m in drain(witness)) == [cp.RPDO1_BASE + n for n in range(0x11, 0x17)]
        assert all(", bus" not in n.name for n in legs.health().nodes)
    with pytest.raises(ValueError, match=r"3 CAN buses for a rig of 2 \(a, b\)"):
        LegNetwork([host, host, host], rig=load_rig(TWO_BUSES))
