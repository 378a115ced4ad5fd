"""What a bus hands back that is not another node's frame: the echoes of our own (udp_multicast), and what is
one despite its flag (SocketCAN's is_rx=False on a frame that another process of this host made)."""

from __future__ import annotations

import os
import time

import can

from drivers.can.bus_network import BusNetwork
from tests.helpers import wait_for


def test_the_echoes_of_our_own_frames_on_udp_multicast_are_not_received_frames() -> None:
    """IP multicast hands a sender its own datagrams back: the log and the bus load would count them twice."""
    group, port = f"239.{os.getpid() % 250 + 1}.{os.getpid() // 250 % 250}.77", 20000 + os.getpid() % 30000
    with can.Bus(interface="udp_multicast", channel=group, port=port) as host, \
            can.Bus(interface="udp_multicast", channel=group, port=port) as other:
        net = BusNetwork(host)
        seen: list[tuple[str, int, bytes]] = []
        net.add_frame_tap(lambda direction, can_id, data, _t: seen.append((direction, can_id, data)))
        net.start_receiving()
        try:
            net.send_messages([(0x080, b""), (0x211, b"\x0f\x00\x01\x02\x03\x04")])
            other.send(can.Message(arbitration_id=0x181, data=b"\x01\x02\x03\x04", is_extended_id=False))
            assert wait_for(lambda: ("rx", 0x181, b"\x01\x02\x03\x04") in seen, 2.0)
            net.send_messages([(0x080, b"")])  # the same frame again: its own echo, not the first one's
            other.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))  # a foreign SYNC
            assert wait_for(lambda: seen.count(("rx", 0x080, b"")) == 1, 2.0)
        finally:
            net.stop_receiving()
    assert [s for s in seen if s[0] == "rx"] == [("rx", 0x181, b"\x01\x02\x03\x04"), ("rx", 0x080, b"")]
    assert [s[1] for s in seen if s[0] == "tx"] == [0x080, 0x211, 0x080]


class _SocketcanFlags(can.BusABC):
    """Hands out frames as python-can's SocketCAN interface does for one made by another process on this host:
    `is_rx=False` (MSG_DONTROUTE, socketcan.py). vcan exists only in the guest; this is the flag alone."""

    def __init__(self, frames: list[can.Message]) -> None:
        super().__init__(channel="vcan-flags")
        self._frames = frames

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Nothing goes out: the test is about what comes in."""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._frames:
            return self._frames.pop(0), False
        time.sleep(min(timeout or 0.0, 0.01))
        return None, False


def test_a_frame_marked_made_on_this_host_by_another_process_is_received() -> None:
    """SocketCAN marks every frame made on this host is_rx=False (MSG_DONTROUTE), those of another process on vcan0
    or can0 among them (the simulator's, a local tool's): such a frame is received, not taken for our own echo."""
    frame = can.Message(arbitration_id=0x701, data=b"\x7f", is_extended_id=False, is_rx=False)
    with _SocketcanFlags([frame]) as bus:
        net = BusNetwork(bus)
        seen: list[tuple[str, int, bytes]] = []
        net.add_frame_tap(lambda direction, can_id, data, _t: seen.append((direction, can_id, data)))
        net.start_receiving()
        try:
            assert wait_for(lambda: ("rx", 0x701, b"\x7f") in seen, 2.0), seen
        finally:
            net.stop_receiving()
