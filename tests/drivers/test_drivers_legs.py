"""LegNetwork without threads (frames pushed into notify) and on real python-can buses."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import time
import tty
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers.can.bus_network import BusNetwork
from drivers.can.network import Network, enlarge_receive_buffer
from drivers.can.slcan import FastSlcanBus
from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.errors import BusError, HeartbeatLost, NodeFault, StaleReadingError
from sim_backend.network import SimNetwork


@pytest.fixture
def net() -> Iterator[LegNetwork]:
    with can.Bus(interface="virtual", channel="legs-unit") as bus:
        yield LegNetwork(bus, use_canopen_nodes=False)  # never started: no thread


def push_readings(net: LegNetwork, values: list[float], counter: int, status: int = 0) -> None:
    for leg, v in enumerate(values):
        net.notify(cp.encoder_tpdo_id(leg), cp.encode_encoder_tpdo(v, counter | status), 0.0)


def test_pushed_frames_become_fresh_readings(net: LegNetwork) -> None:
    t0 = time.monotonic_ns()
    push_readings(net, [100.0, 200.0, 300.0, 400.0, 500.0, 600.0], counter=1)
    r = net.wait_fresh(t0, timeout_s=0.0)
    np.testing.assert_allclose(r.readings_mm, [100, 200, 300, 400, 500, 600])
    assert np.all(r.timestamps_ns >= t0) and np.all(r.age_s < 1.0)
    assert r.status == (1,) * 6


def test_repeated_counter_and_alarm_are_not_fresh(net: LegNetwork) -> None:
    push_readings(net, [1.0] * 6, counter=1)
    t1 = time.monotonic_ns()
    push_readings(net, [1.0] * 6, counter=1)  # frozen: same measurement again
    net.notify(cp.encoder_tpdo_id(0), cp.encode_encoder_tpdo(1.0, 2 | cp.ENC_ALARM), 0.0)
    with pytest.raises(StaleReadingError, match="alarm bit set") as err:
        net.wait_fresh(t1, timeout_s=0.01)
    assert err.value.legs == (1, 2, 3, 4, 5, 6)
    assert "counter frozen" in str(err.value)
    with pytest.raises(StaleReadingError, match="allowed age"):
        time.sleep(0.02)
        net.latest_readings(max_age_s=0.01)


def test_bad_frames_and_failing_callbacks_are_counted_not_raised(net: LegNetwork,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    net.notify(cp.encoder_tpdo_id(2), b"\x00\x01", 0.0)
    net.notify(cp.HEARTBEAT_BASE + 1, b"\x05\x05", 0.0)

    def broken(can_id: int, data: bytearray, timestamp: float) -> None:
        raise RuntimeError("boom")

    net.subscribe(0x123, broken)
    with caplog.at_level(logging.ERROR, logger="drivers.canopen.legs"):
        net.notify(0x123, b"", 0.0)
    health = net.health()
    assert health.protocol_errors == 2 and health.callback_errors == 1
    assert "boom" in caplog.text and "Traceback" in caplog.text  # logger.exception, not str(e)
    net.unsubscribe(0x123, broken)
    net.notify(0x123, b"", 0.0)
    assert net.health().callback_errors == 1


def test_heartbeat_and_emcy_make_the_health(net: LegNetwork) -> None:
    net.notify(cp.HEARTBEAT_BASE + 0x15, bytes([cp.NMTState.OPERATIONAL]), 0.0)
    net.notify(cp.EMCY_BASE + 0x15, cp.encode_emcy(cp.Emcy(0x8611, 0x21)), 0.0)
    # status TPDO by hand: status word FAULT_DISABLED (bits 3..0 0001), actual 12 500 µm
    net.notify(cp.drive_status_id(4), (0x0001).to_bytes(2, "little") + (12_500).to_bytes(4, "little"), 0.0)
    nodes = {n.node_id: n for n in net.health().nodes}
    n = nodes[0x15]
    assert n.nmt_state == cp.NMTState.OPERATIONAL and n.heartbeat_age_s < 1.0
    assert n.emcy_active and n.last_emcy == cp.Emcy(0x8611, 0x21, b"\x00" * 5) and n.emcy_count == 1
    assert n.drive_state == DeviceState.FAULT_DISABLED and n.role == "drive" and n.leg == 5
    assert nodes[0x01].heartbeat_age_s == float("inf")
    problems = net.health().problems(0.35)
    assert any("leg 5" in p and "0x8611" in p for p in problems)
    net.notify(cp.EMCY_BASE + 0x15, cp.encode_emcy(cp.Emcy(0, 0)), 0.0)
    assert not {n.node_id: n for n in net.health().nodes}[0x15].emcy_active


def test_problems_list_exactly_what_check_health_raises(net: LegNetwork) -> None:
    net.notify(cp.EMCY_BASE + 0x15, cp.encode_emcy(cp.Emcy(0x8611, 0x21)), 0.0)
    net.notify(cp.drive_status_id(1), (0x0003).to_bytes(2, "little") + (1000).to_bytes(4, "little"), 0.0)  # FAULT_HOLD
    problems = net.health().problems(math.inf)
    with pytest.raises(NodeFault) as err:
        net.check_health(math.inf)
    assert err.value.node_id == 0x12 and problems == [str(err.value), "drive of leg 5 (node 0x15): EMCY 0x8611 "
                                                      "register 0x21; fix the cause, then reset_faults()"]


def test_check_health_with_every_node_heard_raises_nothing_and_still_raises_each_fault(net: LegNetwork) -> None:
    def beat() -> None:
        for nid in (*cp.ENCODER_NODE_IDS, *cp.DRIVE_NODE_IDS):
            net.notify(cp.HEARTBEAT_BASE + nid, bytes([cp.NMTState.OPERATIONAL]), 0.0)

    beat()
    net.check_health(0.35)  # every node heard, nothing wrong: the check without a snapshot
    time.sleep(0.02)
    with pytest.raises(HeartbeatLost, match=r"no heartbeat for 0\.0\d+ s \(allowed 0\.01 s\)"):
        net.check_health(0.01)
    beat()
    net.subscribe(0x123, lambda *_: print(1 / 0))  # a handler that fails
    net.notify(0x123, b"", 0.0)
    with pytest.raises(BusError, match=r"^1 frame handlers failed since the last check"):
        net.check_health(0.35)
    net.check_health(0.35)  # counted once
    net.notify(cp.drive_status_id(1), (0x0003).to_bytes(2, "little") + (1000).to_bytes(4, "little"), 0.0)
    with pytest.raises(NodeFault, match=r"^drive of leg 2 \(node 0x12\) is in FAULT_HOLD"):
        net.check_health(0.35)
    net.notify(cp.EMCY_BASE + 0x03, cp.encode_emcy(cp.Emcy(0x7305, 0x81)), 0.0)  # a node before it
    with pytest.raises(NodeFault, match=r"^encoder of leg 3 \(node 0x03\): EMCY 0x7305"):
        net.check_health(0.35)


def test_host_and_simulator_share_one_network_shim(caplog: pytest.LogCaptureFixture) -> None:
    sent: list[tuple[int, bytes]] = []
    sim = SimNetwork(lambda can_id, data: sent.append((can_id, data)), lambda: 0)
    assert isinstance(sim, Network) and issubclass(LegNetwork, Network)
    got: list[tuple[int, bytes]] = []
    sim.subscribe(0x123, lambda can_id, data, _t: got.append((can_id, bytes(data))))

    def broken(can_id: int, data: bytearray, timestamp: float) -> None:
        raise ZeroDivisionError("injected")

    sim.subscribe(0x123, broken)
    with caplog.at_level(logging.ERROR):
        sim.notify(0x123, b"\x01", 0.0)
    sim.send_message(0x321, [2, 3])
    assert got == [(0x123, b"\x01")] and sent == [(0x321, b"\x02\x03")]
    assert "ZeroDivisionError" in caplog.text and "Traceback" in caplog.text


def test_setpoints_and_control_words_on_the_wire() -> None:
    with can.Bus(interface="virtual", channel="legs-wire") as host, \
            can.Bus(interface="virtual", channel="legs-wire") as device:
        net = LegNetwork(host, use_canopen_nodes=False)
        net.send_setpoints([1.0, 2.0, 3.0, 4.0, 5.0, 600.1234])
        net.send_control(0x000F)  # R|M|H|D: ACTIVE
        got = [device.recv(1.0) for _ in range(12)]
        with pytest.raises(ValueError, match="six finite"):
            net.send_setpoints([1.0, float("nan"), 3.0, 4.0, 5.0, 6.0])
        with pytest.raises(ValueError, match="six finite"):
            net.send_setpoints([1.0, 2.0])
        assert device.recv(0.05) is None  # nothing half-sent
    assert all(m is not None for m in got)
    # RPDO1 of the shipped CiA 408 drive, by hand: control word U16, then 0x6600:1 INT32 in µm
    first = {m.arbitration_id: bytes(m.data) for m in got[:6] if m is not None}
    assert first[0x216] == (0x0008).to_bytes(2, "little") + (600_123).to_bytes(4, "little")  # INIT, 600.123 mm
    then = {m.arbitration_id: bytes(m.data) for m in got[6:] if m is not None}
    assert then == {0x211 + i: b"\x0f\x00" + round(1000 * v).to_bytes(4, "little")
                    for i, v in enumerate([1.0, 2.0, 3.0, 4.0, 5.0, 600.123])}  # the last set-points, now ACTIVE


def test_the_frame_tap_sees_sent_frames_in_the_order_of_the_bus_whichever_thread_sends() -> None:
    """A CiA 408 RPDO goes out from the loop and from a command's thread alike: the log's order must be the bus's."""
    import threading

    with can.Bus(interface="virtual", channel="tap-order") as host, \
            can.Bus(interface="virtual", channel="tap-order", receive_own_messages=False) as wire:
        net = BusNetwork(host)
        tapped: list[bytes] = []

        def tap(direction: str, can_id: int, data: bytes, _t: int) -> None:
            time.sleep(0.0001)  # a tap that gives the interpreter to the other sender, as a loaded machine would
            tapped.append(data)

        net.add_frame_tap(tap)

        def send(tag: int) -> None:
            for k in range(500):
                net.send_messages([(0x212, bytes([tag]) + k.to_bytes(2, "little"))])

        senders = [threading.Thread(target=send, args=(tag,)) for tag in (1, 2)]
        for sender in senders:
            sender.start()
        for sender in senders:
            sender.join()
        on_bus = []
        while (msg := wire.recv(0.2)) is not None:
            on_bus.append(bytes(msg.data))
    assert len(on_bus) == 1000 and tapped == on_bus


def test_receive_thread_survives_a_dead_serial_port_and_leaves_the_bus_to_its_owner() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = FastSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    try:
        net = LegNetwork(bus, use_canopen_nodes=False, poll_s=0.01).start()
        os.write(master, cp.encode_encoder_tpdo(1.5, 1).hex().upper().join([b"t1815".decode(), "\r"]).encode())
        deadline = time.monotonic() + 1.0
        while net.latest_readings().readings_mm[0] != 1.5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert net.latest_readings().readings_mm[0] == 1.5
        os.close(master)  # the adapter is unplugged
        os.close(slave)
        deadline = time.monotonic() + 1.0
        while net.health().receive_errors == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        thread = net.links[0]._thread  # the bus's receive thread
        assert net.health().receive_errors >= 1 and thread is not None and thread.is_alive()
        net.close()
        assert not bus._is_shutdown  # LegNetwork never shuts the caller's bus
    finally:
        with contextlib.suppress(can.CanError, OSError):
            bus.shutdown()
        bus._is_shutdown = True


def test_fast_slcan_reads_what_stock_slcan_reads() -> None:
    lines = b"t18150011223344\rt701105\r\rt0800\rT123456782ABCD\r"
    out = {}
    for cls in (FastSlcanBus, can.interfaces.slcan.slcanBus):
        master, slave = os.openpty()
        tty.setraw(slave)
        with cls(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
            os.write(master, lines)
            msgs = [bus.recv(0.5) for _ in range(4)]
        os.close(master)
        os.close(slave)
        out[cls] = [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in msgs if m is not None]
    assert out[FastSlcanBus] == out[can.interfaces.slcan.slcanBus]
    assert out[FastSlcanBus][0] == (0x181, bytes.fromhex("0011223344"), False)
    assert len(out[FastSlcanBus]) == 4


def test_fast_slcan_hands_over_every_frame_it_holds_as_stock_slcan_reads_them() -> None:
    """`recv_frames` (no can.Message) against python-can's own parser, on classic, extended, remote and FD lines."""
    lines = b"t18150011223344\rt701105\r\rt0800\rT123456782ABCD\rr1232\rR000001230\rd2019" + b"AB" * 12 + b"\r"
    master, slave = os.openpty()
    tty.setraw(slave)
    with can.interfaces.slcan.slcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
        os.write(master, lines)
        stock = [bus.recv(0.5) for _ in range(7)]
    with FastSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
        os.write(master, lines)
        deadline = time.monotonic() + 2.0
        frames: list[tuple[int, bytearray, bool, float]] = []
        while len(frames) < 7 and time.monotonic() < deadline:
            frames += bus.recv_frames(0.1)
    os.close(master)
    os.close(slave)
    assert [(f[0], bytes(f[1]), f[2]) for f in frames] == [
        (m.arbitration_id, bytes(m.data), m.is_remote_frame) for m in stock if m is not None]
    assert len(frames) == 7 and frames[-1][1] == bytearray(b"\xab" * 12) and bus.bad_lines == 0


def test_an_unreadable_line_from_the_adapter_is_a_receive_error_and_the_frames_around_it_are_kept() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = FastSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    tpdo = [f"t{cp.TPDO1_BASE + leg:03X}5{cp.encode_encoder_tpdo(1.5 + leg, 1).hex().upper()}\r" for leg in (1, 2, 3)]

    def wait_for_leg(net: LegNetwork, leg: int, value: float) -> None:
        deadline = time.monotonic() + 2.0
        while net.latest_readings().readings_mm[leg - 1] != value and time.monotonic() < deadline:
            time.sleep(0.005)

    try:
        with LegNetwork(bus, use_canopen_nodes=False, poll_s=0.01) as net:
            os.write(master, (tpdo[0] + "t18Z5!!\r" + tpdo[1] + "t1832AB\r").encode())  # garbage; a short frame
            wait_for_leg(net, 2, 3.5)
            health = net.health()
            assert list(net.latest_readings().readings_mm[:2]) == [2.5, 3.5]
            assert health.receive_errors == 2 and "unreadable line" in health.last_error and "t1832AB" in health.last_error
        with LegNetwork(bus, use_canopen_nodes=False, poll_s=0.01) as net:  # a new receive thread on the same bus
            os.write(master, tpdo[2].encode())
            wait_for_leg(net, 3, 4.5)
            assert net.latest_readings().readings_mm[2] == 4.5 and net.health().receive_errors == 0
    finally:
        bus.shutdown()
        os.close(master)
        os.close(slave)


def _read_all(master: int, size: int, timeout_s: float = 1.0, until: bytes = b"") -> bytes:
    data, deadline = b"", time.monotonic() + timeout_s
    while (len(data) < size or not data.endswith(until)) and time.monotonic() < deadline:
        with contextlib.suppress(BlockingIOError):
            data += os.read(master, 4096)
    return data


@pytest.mark.parametrize("send", ["send_setpoints", "send_cycle"])
def test_setpoints_over_fast_slcan_are_one_write_of_what_stock_slcan_sends(monkeypatch: pytest.MonkeyPatch,
                                                                          send: str) -> None:
    """Six set-points alone, or a cycle's SYNC and its six set-points (`send_cycle`, what the loop sends)."""
    setpoints = [500.0, 512.5, 640.0, 700.25, 333.0, 1000.0]
    sync = send == "send_cycle"
    wire, writes = {}, {}
    real_write = os.write
    for cls in (FastSlcanBus, can.interfaces.slcan.slcanBus):
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        with cls(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
            opening = _read_all(master, 1, timeout_s=5.0, until=b"O\rO\r")  # close, bitrate, open
            assert opening.endswith(b"O\rO\r"), opening
            port_fd = bus.serialPortOrig.fd
            assert port_fd is not None
            calls: list[int] = []

            def counted_write(fd: int, data: bytes, port_fd: int | None = port_fd, calls: list[int] = calls) -> int:
                calls += [fd] if fd == port_fd else []
                return real_write(fd, data)

            monkeypatch.setattr(os, "write", counted_write)
            getattr(LegNetwork(bus, use_canopen_nodes=False), send)(setpoints)
            monkeypatch.setattr(os, "write", real_write)
            wire[cls] = _read_all(master, 6 * 18 + 6 * sync)  # "t2116" + 12 hex digits + CR a set-point
            writes[cls] = len(calls)
        os.close(master)
        os.close(slave)
    assert wire[FastSlcanBus] == wire[can.interfaces.slcan.slcanBus]
    lines = wire[FastSlcanBus].split(b"\r")[:-1]
    assert lines[:sync] == [b"t0800"] * sync  # the SYNC first: COB-ID 0x080, no data (CiA 301)
    assert [int(line[1:4], 16) for line in lines[sync:]] == [cp.RPDO1_BASE + node for node in cp.DRIVE_NODE_IDS]
    assert writes[FastSlcanBus] == 1 and writes[can.interfaces.slcan.slcanBus] == 6 + sync


def test_remote_frames_go_out_as_stock_slcan_writes_them_and_a_frame_too_long_is_refused() -> None:
    wire = {}
    for cls in (FastSlcanBus, can.interfaces.slcan.slcanBus):
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        with cls(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
            assert _read_all(master, 1, timeout_s=5.0, until=b"O\rO\r").endswith(b"O\rO\r")
            network = BusNetwork(bus)
            network.send_message(0x701, b"\x00", remote=True)
            network.send_message(0x000, b"\x01\x05")
            if cls is FastSlcanBus:
                with pytest.raises(can.CanError, match="not a classic 11-bit frame"):
                    network.send_message(0x201, bytes(9))
            wire[cls] = _read_all(master, 10, until=b"\r")
        os.close(master)
        os.close(slave)
    assert wire[FastSlcanBus] == wire[can.interfaces.slcan.slcanBus] == b"r7010\rt00020105\r"


def test_fast_slcan_waits_for_room_when_the_port_is_full() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    frame = can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)
    try:
        with FastSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0) as bus:
            with pytest.raises(can.CanOperationError, match="write timeout"):
                for _ in range(100_000):  # nobody reads the far end: the pty fills up
                    bus.send(frame, timeout=0.05)
            drained = len(_read_all(master, 10**6, timeout_s=0.2))
            bus.send(frame)  # room again: the next frame goes through whole
            assert drained > 1000 and _read_all(master, 22).endswith(b"t2018" + b"0" * 16 + b"\r")
    finally:
        os.close(master)
        os.close(slave)


def test_send_messages_keeps_order_on_a_bus_without_batches() -> None:
    with can.Bus(interface="virtual", channel="legs-batch") as tx, \
            can.Bus(interface="virtual", channel="legs-batch") as rx:
        taps: list[tuple[str, int, bytes]] = []
        net = LegNetwork(tx, use_canopen_nodes=False)
        net.add_frame_tap(lambda direction, can_id, data, _t: taps.append((direction, can_id, data)))
        frames = [(0x201 + i, bytes([i] * (i + 1))) for i in range(5)]
        net.send_messages(frames)
        received = [rx.recv(1.0) for _ in frames]
    assert [(m.arbitration_id, bytes(m.data)) for m in received if m is not None] == frames
    assert taps == [("tx", i, d) for i, d in frames]


def test_the_receive_buffer_is_enlarged_on_a_socket_and_left_alone_without_one() -> None:
    with can.Bus(interface="virtual", channel="no-socket") as bus:
        assert enlarge_receive_buffer(bus) is None  # virtual, slcan: no kernel socket to enlarge

    class SocketBus:  # the attribute python-can's SocketcanBus has; a UDP socket takes the same options
        socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    with SocketBus.socket:
        granted = enlarge_receive_buffer(SocketBus(), 1 << 20)
        assert granted == SocketBus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if os.geteuid() == 0:  # SO_RCVBUFFORCE: beyond net.core.rmem_max; the kernel counts twice the size
            assert granted == 2 << 20
