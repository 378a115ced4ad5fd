"""`NodeManager`: NMT and SDO of the twelve leg nodes, their heartbeats, and the controller's own heartbeat.

NMT commands and SDO go through the canopen library (`NmtMaster`, one `RemoteNode` per node with the object
dictionaries of drivers/canopen/eds/), on the `BusNetwork` as their network object. Heartbeats of the nodes give
their NMT state and age. The controller's heartbeat (`start_heartbeat`) is sent by a thread of this process
through the network's send lock while no control loop runs (the start-up, the end); the loop takes it over
(`take_heartbeat`: the thread stops, the loop's cycle sends the frame with its SYNC) and hands it back when it
ends (`give_back_heartbeat`), so a stalled loop falls silent, which is what the drives' watchdog (0x1016,
`configure_drive_watchdog`) must see. Not `bus.send_periodic`: on socketcan that is the kernel's BCM, which
beats on for a hung process, and python-can's thread would bypass the send lock of a serial adapter.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import canopen

from drivers.can import BusNetwork, MultiBusNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.encoders import NEVER
from drivers.errors import ConfigMismatch, NodeFault, NodeStateError, ProtocolError

logger = logging.getLogger(__name__)


class NodeManager:
    """NMT master, SDO client and heartbeat bookkeeping of the nodes `roles` names; see the module docstring."""

    def __init__(self, network: BusNetwork | MultiBusNetwork, roles: dict[int, str], *,
                 use_canopen_nodes: bool = True, on_bootup: Callable[[int], None] | None = None,
                 devices: dict[int, Any] | None = None) -> None:
        self._network = network
        self._on_bootup = on_bootup
        self._cond = threading.Condition()
        self.heartbeat_ns = dict.fromkeys(roles, NEVER)
        self.nmt_states: dict[int, int | None] = dict.fromkeys(roles)
        for nid in roles:
            network.subscribe(cp.HEARTBEAT_BASE + nid, self._on_heartbeat)
        self.nmt = canopen.nmt.NmtMaster(0)
        self.nmt.network = network  # type: ignore[assignment]
        self.nodes: dict[int, canopen.RemoteNode] = {}
        if use_canopen_nodes:
            for nid, role in roles.items():
                od = (devices or {}).get(nid)  # a parsed device file of the rig, else our shipped EDS
                node = canopen.RemoteNode(nid, od if od is not None else str(cp.eds_path(role)))
                node.associate_network(network)  # type: ignore[arg-type]
                self.nodes[nid] = node
        self._beat: threading.Thread | None = None
        self._beat_stop = threading.Event()
        self._beat_args: tuple[float, int] | None = None  # (period s, node id) of the heartbeat that is on
        self._beat_by_loop = False  # the control loop sends it (take_heartbeat)
        self.heartbeat_failures = 0

    def close(self) -> None:
        """Stop the controller heartbeat and detach the canopen nodes."""
        self.stop_heartbeat()
        for node in self.nodes.values():
            node.remove_network()
        self.nodes = {}

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        nid = can_id - cp.HEARTBEAT_BASE
        if len(data) != 1:
            raise ProtocolError(f"heartbeat of node 0x{nid:02X} has {len(data)} bytes, expected 1")
        with self._cond:
            self.heartbeat_ns[nid] = time.monotonic_ns()
            self.nmt_states[nid] = data[0] & 0x7F
            self._cond.notify_all()
        if data[0] == cp.NMTState.BOOTUP and self._on_bootup is not None:
            self._on_bootup(nid)

    def set_state(self, state: str) -> None:
        """NMT command to all nodes, as canopen names the state ("OPERATIONAL", "STOPPED", "RESET", ...)."""
        self.nmt.state = state

    def wait_state(self, state: cp.NMTState, timeout_s: float) -> None:
        """Wait until every node's heartbeat reports `state`; NodeStateError naming the others on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                behind = [nid for nid, s in self.nmt_states.items() if s != state]
                if not behind:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    names = ", ".join(f"0x{nid:02X}: {_state_name(self.nmt_states[nid])}" for nid in behind)
                    raise NodeStateError(f"nodes not {state.name} after {timeout_s} s ({names}); "
                                         "check power, wiring, bit rate and node ids")
                self._cond.wait(remaining)

    def heartbeats(self) -> tuple[dict[int, int], dict[int, int | None]]:
        """(last heartbeat time ns, NMT state code) of every node, copied under the lock."""
        with self._cond:
            return dict(self.heartbeat_ns), dict(self.nmt_states)

    # --- SDO --------------------------------------------------------------------------------------------

    def set_sdo_timeout(self, timeout_s: float) -> None:
        """The SDO response timeout of every node's canopen client, s."""
        for node in self.nodes.values():
            node.sdo.RESPONSE_TIMEOUT = timeout_s

    def sdo_read(self, node_id: int, index: int, subindex: int = 0) -> bytes:
        """Read an object over SDO (canopen client); NodeFault if the node does not answer."""
        try:
            return bytes(self.nodes[node_id].sdo.upload(index, subindex))
        except KeyError:
            raise ValueError(f"unknown node id 0x{node_id:02X}") from None
        except (canopen.sdo.SdoAbortedError, canopen.sdo.SdoCommunicationError) as exc:
            raise NodeFault(node_id, f"SDO read 0x{index:04X}:{subindex} from node 0x{node_id:02X} failed: "
                            f"{exc}; is the node powered and not STOPPED?") from exc

    def sdo_write(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """Write an object over SDO (canopen client); NodeFault if the node refuses or does not answer."""
        try:
            self.nodes[node_id].sdo.download(index, subindex, data)
        except KeyError:
            raise ValueError(f"unknown node id 0x{node_id:02X}") from None
        except (canopen.sdo.SdoAbortedError, canopen.sdo.SdoCommunicationError) as exc:
            raise NodeFault(node_id, f"SDO write 0x{index:04X}:{subindex} to node 0x{node_id:02X} failed: "
                            f"{exc}; is the node powered and not STOPPED?") from exc

    def download_many(self, writes: Sequence[tuple[int, int, int, bytes]], timeout_s: float) -> list[str]:
        """Expedited SDO downloads (CiA 301) to several nodes at once: all requests in one batch, then the
        answers within one deadline (a controlled stop must not wait node after node). `writes`: (node id,
        index, subindex, 1..4 data bytes). Returns one line per node that refused or did not answer."""
        answers: dict[int, bytes] = {}
        cond = threading.Condition()

        def on_answer(can_id: int, data: bytearray, timestamp: float) -> None:
            with cond:
                answers[can_id - cp.SDO_TX_BASE] = bytes(data)
                cond.notify_all()

        ids = {nid for nid, *_ in writes}
        for nid in ids:
            self._network.subscribe(cp.SDO_TX_BASE + nid, on_answer)
        try:
            frames = [(cp.SDO_RX_BASE + nid, bytes([0x23 | ((4 - len(data)) << 2)]) + struct.pack("<HB", index, sub)
                       + data.ljust(4, b"\x00")) for nid, index, sub, data in writes]
            self._network.send_messages(frames)
            deadline = time.monotonic() + timeout_s
            with cond:
                while len(answers) < len(ids) and (remaining := deadline - time.monotonic()) > 0:
                    cond.wait(remaining)
                got = dict(answers)
        finally:
            for nid in ids:
                self._network.unsubscribe(cp.SDO_TX_BASE + nid, on_answer)
        errors = []
        for nid, index, sub, _ in writes:
            answer = got.get(nid)
            if answer is None:
                errors.append(f"node 0x{nid:02X} 0x{index:04X}:{sub}: no SDO answer within {timeout_s} s")
            elif answer[0] == 0x80:
                code = int.from_bytes(answer[4:8], "little")
                errors.append(f"node 0x{nid:02X} 0x{index:04X}:{sub}: refused, SDO abort 0x{code:08X}")
        return errors

    def write_u32_checked(self, node_id: int, index: int, subindex: int, value: int, what: str) -> None:
        """SDO-write an UNSIGNED32 and read it back; ConfigMismatch if the node kept another value."""
        self.sdo_write(node_id, index, subindex, struct.pack("<I", value))
        raw = self.sdo_read(node_id, index, subindex)
        found = int.from_bytes(raw[:4].ljust(4, b"\x00"), "little")
        if len(raw) != 4 or found != value:
            raise ConfigMismatch(node_id, index, subindex, value, found, what)

    def configure_watchdog(self, drive_ids: Sequence[int], timeout_ms: int,
                           producer_id: int = cp.CONTROLLER_NODE_ID) -> None:
        """Make each drive consume the controller heartbeat with `timeout_ms` (0x1016:1; 0 = off), read back."""
        value = cp.encode_consumer_heartbeat(producer_id, timeout_ms)
        for nid in drive_ids:
            self.write_u32_checked(nid, cp.OD_CONSUMER_HEARTBEAT, 1, value,
                                   f"consumer heartbeat (node 0x{producer_id:02X}, {timeout_ms} ms)")

    # --- the controller's own heartbeat ------------------------------------------------------------------

    def start_heartbeat(self, period_s: float = cp.HEARTBEAT_MS / 1000, node_id: int = cp.CONTROLLER_NODE_ID) -> None:
        """Send the controller heartbeat (0x700 + node_id, OPERATIONAL) every `period_s` s (idempotent)."""
        if not 0.001 <= period_s <= 65.535:
            raise ValueError(f"heartbeat period must be 1 ms .. 65.535 s, got {period_s} s")
        if self._beat is not None and self._beat.is_alive():
            return
        self._beat_args, self._beat_by_loop = (period_s, node_id), False
        self._beat_stop.clear()
        self._beat = threading.Thread(target=self._beat_loop, args=(period_s, node_id),
                                      name="can-heartbeat", daemon=True)
        self._beat.start()

    def stop_heartbeat(self) -> None:
        """Stop the controller heartbeat, the thread's or the loop's (the drives' watchdog then fires); idempotent."""
        self._end_beat_thread()
        self._beat_args, self._beat_by_loop = None, False

    def _end_beat_thread(self) -> None:
        self._beat_stop.set()
        if self._beat is not None:
            self._beat.join(timeout=5.0)
            self._beat = None

    def take_heartbeat(self) -> tuple[int, bytes, float] | None:
        """The control loop sends the heartbeat from now on: the thread stops; (CAN id, data, period s) of the
        frame to send, or None when no heartbeat is on (nothing to send)."""
        if self._beat_args is None:
            return None
        self._end_beat_thread()
        self._beat_by_loop = True
        period_s, node_id = self._beat_args
        return cp.HEARTBEAT_BASE + node_id, bytes([cp.NMTState.OPERATIONAL]), period_s

    def give_back_heartbeat(self) -> None:
        """The control loop has ended: the thread beats again (its first beat at once) if the loop had it."""
        if self._beat_by_loop and self._beat_args is not None:
            self.start_heartbeat(*self._beat_args)

    def _beat_loop(self, period_s: float, node_id: int) -> None:
        can_id, data = cp.HEARTBEAT_BASE + node_id, bytes([cp.NMTState.OPERATIONAL])
        next_t = time.monotonic()
        while True:
            try:
                self._network.send_message(can_id, data)
            except Exception:  # the bus is in trouble: the loop's own sends say so; keep beating
                self.heartbeat_failures += 1
                if self.heartbeat_failures == 1 or self.heartbeat_failures % 100 == 0:
                    logger.exception("sending the controller heartbeat failed (%d times)", self.heartbeat_failures)
            next_t += period_s
            now = time.monotonic()
            if next_t < now:  # late by more than a period (a pause): beat on from now, no burst
                next_t = now
            if self._beat_stop.wait(next_t - now):
                return


def _state_name(code: int | None) -> str:
    return "no heartbeat" if code is None else hex(code)
