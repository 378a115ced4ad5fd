"""The simulator's wire time (sim_backend.bus_timing) on a fake clock: arbitration by id, one frame at a time at
its bit time, no pre-emption, and an overloaded bus that queues; then the wire thread in a running simulator.

Frame times by hand from the CAN 2.0A format at 1 Mbit/s (1 µs a bit; tests/drivers/test_drivers_bit_time.py walks
the stuff bits): SOF 1 + id 11 + RTR, IDE, r0 3 + DLC 4 + data 8n + CRC 15, its stuff bits, CRC delimiter 1 +
ACK 2 + EOF 7, and the 3-bit intermission after the frame. A frame reaches the others with its last EOF bit.
- SYNC 0x080, no data: 34 + 4 stuff + 10 = 48 bits to its EOF, 51 with the intermission.
- NMT 0x000 01 00: 50 + 5 stuff + 10 = 65 bits, 68 with the intermission.
- RPDO 0x211, six zero bytes: 82 + 10 stuff + 10 = 102 bits, 105 with the intermission.
"""

from __future__ import annotations

import math

import can

from drivers.canopen import protocol as cp
from sim_backend.bus_timing import WireSchedule
from sim_backend.simulator import SimConfig, Simulator, control_call
from tests.helpers import REPO_ROOT, wait_for

US = 1000  # ns
SYNC = (0x080, b"")
NMT_START = (0x000, b"\x01\x00")
RPDO = (0x211, bytes(6))


class Station:
    """A sender on the fake wire."""

    def __init__(self, name: str) -> None:
        self.name = name


def delivered(wire: WireSchedule, until_ns: int) -> list[tuple[int, str, tuple[int, bytes]]]:
    wire.advance(until_ns)
    return [(t, source.name, frame) for t, source, frame in wire.take_ready()]


def test_two_frames_at_once_go_lowest_id_first_the_second_one_frame_time_later() -> None:
    wire = WireSchedule(1_000_000)
    host, other = Station("host"), Station("other")
    wire.offer(host, [SYNC], 0)
    wire.offer(other, [NMT_START], 0)  # the same instant: both in the arbitration
    assert delivered(wire, 1000 * US) == [(65 * US, "other", NMT_START),  # 68 - 3 intermission
                                          ((68 + 48) * US, "host", SYNC)]  # 51 µs later: its 48 bits + 3 before it
    # the emulated nodes are one transmitter per id: their frames arbitrate among themselves
    nodes = Station("nodes")
    wire = WireSchedule(1_000_000, per_id_sources=[nodes])
    wire.offer(nodes, [RPDO, SYNC], 0)
    assert delivered(wire, 1000 * US) == [(48 * US, "nodes", SYNC), ((51 + 102) * US, "nodes", RPDO)]
    # a link (a host's adapter) is one FIFO: its frames go in the order it sent them
    wire = WireSchedule(1_000_000)
    wire.offer(host, [RPDO, SYNC], 0)
    assert delivered(wire, 1000 * US) == [(102 * US, "host", RPDO), ((105 + 48) * US, "host", SYNC)]
    assert wire.stats(1000 * US)["longest_delay_us"] == 105.0  # the SYNC waited for the RPDO


def test_a_frame_on_the_wire_is_not_pre_empted() -> None:
    wire = WireSchedule(1_000_000)
    host, nodes = Station("host"), Station("nodes")
    wire.offer(host, [RPDO], 0)
    wire.offer(nodes, [SYNC], 10 * US)  # a lower id, while the RPDO is on the wire
    assert delivered(wire, 101 * US) == []
    assert wire.stats(101 * US)["queued"] == 1
    assert delivered(wire, 1000 * US) == [(102 * US, "host", RPDO), ((105 + 48) * US, "nodes", SYNC)]
    assert wire.stats(1000 * US)["longest_delay_us"] == 95.0  # 105 - 10


def test_an_offered_load_over_100_percent_grows_the_queue_and_the_delay() -> None:
    host = Station("host")
    wire = WireSchedule(1_000_000, fifo_frames=100_000)
    seen = []
    t = 0
    for k in range(26_000):  # a SYNC every 40 µs: 51/40 = 127.5 % of the bus
        t = 40 * US * k
        wire.offer(host, [SYNC], t)
        if k in (5_000, 25_999):
            seen.append((t, wire.stats(t + 1)))
    for t, stats in seen:
        started = math.ceil((t + 1) / (51 * US))  # back to back from 0: frame n starts at 51 n µs
        assert stats["frames"] == started
        assert stats["queued"] == (t // (40 * US) + 1) - started
        assert stats["longest_delay_us"] == (started - 1) * (51 - 40)  # frame n came at 40 n µs
    early, late = (stats for _, stats in seen)
    assert late["queued"] > early["queued"] > 0 and late["longest_delay_us"] > early["longest_delay_us"]
    assert late["load_pct"] == 100.0 and late["mean_load_pct"] == 100.0  # the whole first second busy
    assert wire.stats(t)["dropped"] == 0


def test_a_bus_half_loaded_is_half_busy_and_nothing_waits() -> None:
    host = Station("host")
    wire = WireSchedule(1_000_000)
    for k in range(11_000):  # a SYNC every 102 µs
        wire.offer(host, [SYNC], 102 * US * k)
    wire.advance(102 * US * 11_000)
    stats = wire.stats(102 * US * 11_000)
    # 9804 frames start in the first second (the last at 999 906 µs): 9804 x 51 µs busy
    assert stats["load_pct"] == round(100 * 9804 * 51 / 1e6, 2) == 50.0
    assert stats["queued"] == 0 and stats["longest_delay_us"] == 0.0 and stats["max_queued"] == 1


def test_a_full_fifo_drops_and_a_node_replaces_its_waiting_frame() -> None:
    host, nodes = Station("host"), Station("nodes")
    wire = WireSchedule(1_000_000, fifo_frames=2, per_id_sources=[nodes])
    wire.offer(host, [(0x211, b"\x01"), (0x212, b"\x02"), (0x213, b"\x03")], 0)  # the third finds it full
    wire.offer(nodes, [(0x181, b"old"), (0x182, b"x")], 1 * US)  # 0x211 is on the wire since 0
    wire.offer(nodes, [(0x181, b"new")], 5 * US)  # its 0x181 still waits: replaced
    frames = [frame for _, _, frame in delivered(wire, 10_000 * US)]
    assert frames == [(0x211, b"\x01"), (0x181, b"new"), (0x182, b"x"), (0x212, b"\x02")]
    stats = wire.stats(10_000 * US)
    assert (stats["dropped"], stats["overwritten"], stats["queued"], stats["max_queued"]) == (1, 1, 0, 3)


def test_a_running_simulator_delivers_through_its_wire_in_id_order() -> None:
    with Simulator(SimConfig(transport="virtual", channel="wire-time", seed=1, bus_timing=True)) as sim, \
            can.Bus(interface="virtual", channel="wire-time") as bus:
        assert sim.endpoints()["bus_timing"] is True
        bus.send(can.Message(arbitration_id=cp.NMT_ID, data=NMT_START[1], is_extended_id=False))
        assert wait_for(lambda: all(n.nmt.state == "OPERATIONAL" for n in sim.nodes.nodes.values()), 5.0)
        while bus.recv(0.05) is not None:
            pass
        bus.send(can.Message(arbitration_id=cp.SYNC_ID, is_extended_id=False))
        answers: list[int] = []
        while len(answers) < cp.LEGS and (msg := bus.recv(2.0)) is not None:
            if cp.TPDO1_BASE < msg.arbitration_id < cp.TPDO1_BASE + 0x10:
                answers.append(msg.arbitration_id)
        assert answers == [cp.encoder_tpdo_id(leg) for leg in range(cp.LEGS)]
        reply = control_call(sim, {"call": "bus_timing", "kwargs": {"reset": True}})
        assert reply["ok"], reply
        (wire,) = reply["result"]["buses"]
        assert wire["bus"] == "a" and wire["bitrate"] == cp.BITRATE and wire["frames"] >= 2 + cp.LEGS
        assert wire["queued"] == 0 and wire["longest_delay_us"] > 0  # six TPDOs at once: five waited
    off = Simulator(SimConfig(transport="virtual", channel="no-wire-time"))  # not started: nothing to time
    try:
        assert control_call(off, {"call": "bus_timing"})["error"].endswith("start it with --bus-timing")
    finally:
        off.stop()


def test_each_bus_of_a_rig_has_its_own_wire() -> None:
    rig = str(REPO_ROOT / "configs" / "rig-two-buses.toml")  # legs 1-3 on bus a, 4-6 on bus b
    with Simulator(SimConfig(transport="virtual", channel="wire-two", rig_path=rig, bus_timing=True)) as sim, \
            can.Bus(interface="virtual", channel="wire-two-a") as bus_a:
        bus_a.send(can.Message(arbitration_id=cp.NMT_ID, data=NMT_START[1], is_extended_id=False))
        assert wait_for(lambda: all(sim.nodes.nodes[n].nmt.state == "OPERATIONAL" for n in (1, 2, 3)), 5.0)
        while bus_a.recv(0.05) is not None:
            pass
        bus_a.send(can.Message(arbitration_id=cp.SYNC_ID, is_extended_id=False))
        answers: list[int] = []
        while len(answers) < 3 and (msg := bus_a.recv(2.0)) is not None:
            if cp.TPDO1_BASE < msg.arbitration_id < cp.TPDO1_BASE + 0x10:
                answers.append(msg.arbitration_id)
        assert answers == [0x181, 0x182, 0x183]
        wires = sim.bus_timing()["buses"]
    assert [(w["bus"], w["bitrate"]) for w in wires] == [("a", cp.BITRATE), ("b", cp.BITRATE)]
    assert all(w["frames"] > 0 for w in wires)  # bus b: its own nodes' heartbeats
