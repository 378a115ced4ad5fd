"""Health of the leg network: EMCY bookkeeping, the `NetworkHealth` snapshot, and the one place that decides
what counts as a problem (`NetworkHealth.node_faults`, `raise_for`), used by `problems()` and `check_health()`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from drivers.can.network import Network
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.errors import BusError, HeartbeatLost, NodeFault, ProtocolError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeHealth:
    """What the host knows of one node: heartbeat age (s, inf if none yet), NMT state, last EMCY, drive state."""

    node_id: int
    role: str  # "encoder" or "drive"
    leg: int  # 1-based
    nmt_state: cp.NMTState | None
    heartbeat_age_s: float
    emcy_active: bool
    last_emcy: cp.Emcy | None
    emcy_count: int
    drive_state: DeviceState | None
    status_word: int | None

    @property
    def name(self) -> str:
        """How messages name the node, e.g. "drive of leg 5 (node 0x15)"."""
        return f"{self.role} of leg {self.leg} (node 0x{self.node_id:02X})"


@dataclass(frozen=True)
class NetworkHealth:
    """Health of all twelve nodes plus the receive-side error counters."""

    nodes: tuple[NodeHealth, ...]
    frames_received: int
    receive_errors: int
    callback_errors: int
    protocol_errors: int
    last_error: str
    error_frames: int = 0  # CAN error frames reported by the interface
    receiver_alive: bool = True  # False once the receive thread has stopped after start()

    def node_faults(self, max_heartbeat_age_s: float) -> list[NodeFault]:
        """Every node problem as the error `check_health` raises for it: lost heartbeat, active EMCY, FAULT."""
        out: list[NodeFault] = []
        for n in self.nodes:
            if n.heartbeat_age_s > max_heartbeat_age_s:
                out.append(HeartbeatLost(n.node_id, f"{n.name}: no heartbeat for {n.heartbeat_age_s:.3f} s "
                                         f"(allowed {max_heartbeat_age_s} s); check its power and CAN connection"))
            if n.emcy_active and n.last_emcy is not None:
                out.append(NodeFault(n.node_id, f"{n.name}: EMCY 0x{n.last_emcy.code:04X} register "
                                     f"0x{n.last_emcy.register:02X}; fix the cause, then reset_faults()"))
            if n.drive_state is not None and n.drive_state.fault:
                out.append(NodeFault(n.node_id, f"{n.name} is in {n.drive_state.name} (status word "
                                     f"0x{n.status_word or 0:04X}); fix the cause, then reset_faults()"))
        return out

    def problems(self, max_heartbeat_age_s: float) -> list[str]:
        """Readable list of everything wrong (receive thread, error frames, then `node_faults`)."""
        out = [] if self.receiver_alive else ["the CAN receive thread is not running"]
        if self.error_frames:
            out.append(f"{self.error_frames} CAN error frames")
        return out + [str(fault) for fault in self.node_faults(max_heartbeat_age_s)]


Counts = tuple[int, int, int]  # error frames, receive errors, callback errors


def raise_for(health: NetworkHealth, checked: Counts, max_heartbeat_age_s: float, died: str) -> None:
    """Raise BusError for link trouble since the counts `checked`, else the first node fault."""
    counts = (health.error_frames, health.receive_errors, health.callback_errors)
    new = [now - before for now, before in zip(counts, checked, strict=True)]
    if not health.receiver_alive:
        raise BusError(f"the CAN receive thread is not running ({died or 'it stopped'}); "
                       "no frame is read. Fix: close and reopen the connection (see the log for the traceback)")
    if new[0]:
        raise BusError(f"{new[0]} CAN error frames since the last check ({counts[0]} in all; last: "
                       f"{health.last_error}). Fix: check the bus termination, wiring, bit rate and bus load")
    if new[1]:
        raise BusError(f"receiving from the CAN interface failed {new[1]} times since the last check "
                       f"(last: {health.last_error}). Fix: check the adapter, its cable and its driver")
    if new[2]:
        raise BusError(f"{new[2]} frame handlers failed since the last check (last: {health.last_error}); "
                       "the readings may be incomplete. Fix: see the log for the traceback")
    faults = health.node_faults(max_heartbeat_age_s)
    if faults:
        raise faults[0]


class EmcyMonitor:
    """The last EMCY of every node, whether it is active, and how many there were."""

    def __init__(self, network: Network, roles: dict[int, tuple[str, int]]) -> None:
        self._roles = roles  # node id -> (role, 1-based leg)
        self._lock = threading.Lock()
        self.last: dict[int, cp.Emcy | None] = dict.fromkeys(roles)
        self.active = dict.fromkeys(roles, False)
        self.count = dict.fromkeys(roles, 0)
        for nid in roles:
            network.subscribe(cp.EMCY_BASE + nid, self._on_emcy)

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        nid = can_id - cp.EMCY_BASE
        try:
            emcy = cp.decode_emcy(data)
        except cp.FrameError as exc:
            raise ProtocolError(f"EMCY of node 0x{nid:02X}: {exc}") from exc
        with self._lock:
            self.last[nid] = emcy
            self.active[nid] = emcy.code != cp.EMCY_RESET
            self.count[nid] += emcy.code != cp.EMCY_RESET
        if emcy.code != cp.EMCY_RESET:
            role, leg = self._roles[nid]
            logger.warning("EMCY 0x%04X (register 0x%02X) from %s of leg %d", emcy.code, emcy.register, role, leg)

    def clear(self, node_id: int) -> None:
        """A node booted: its EMCY is no longer active."""
        with self._lock:
            self.active[node_id] = False

    def snapshot(self) -> tuple[dict[int, cp.Emcy | None], dict[int, bool], dict[int, int]]:
        """(last EMCY, active, count) of every node, copied under the lock."""
        with self._lock:
            return dict(self.last), dict(self.active), dict(self.count)
