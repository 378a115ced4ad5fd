"""Health of the leg network: EMCY bookkeeping, the `NetworkHealth` snapshot, and the one place that decides
what counts as a problem (`NetworkHealth.node_faults`, `raise_for`), used by `problems()` and `check_health()`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

from drivers.can import LinkHealth
from drivers.can.network import Network
from drivers.canopen import protocol as cp
from drivers.canopen.cia408 import DeviceState
from drivers.canopen.encoders import NEVER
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
    bus: str = ""  # the node's bus, named when the rig runs over several

    @property
    def name(self) -> str:
        """How messages name the node, e.g. "drive of leg 5 (node 0x15)" or "... (node 0x15, bus b)"."""
        return f"{self.role} of leg {self.leg} (node 0x{self.node_id:02X}{', bus ' + self.bus if self.bus else ''})"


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
    links: tuple[LinkHealth, ...] = ()  # per bus (one transport each); named in messages when there are several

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
        out: list[str] = []
        for link in self._links(""):
            named = len(self.links) > 1
            out += [] if link.alive else [f"the CAN receive thread{' of bus ' + link.name if named else ''} is not "
                                          "running"]
            if link.error_frames:
                out.append(f"{link.error_frames} CAN error frames{' on bus ' + link.name if named else ''}")
        return out + [str(fault) for fault in self.node_faults(max_heartbeat_age_s)]

    def _links(self, died: str) -> tuple[LinkHealth, ...]:
        """The buses, or the totals as one for a snapshot made without them."""
        return self.links or (LinkHealth("", self.frames_received, self.receive_errors, self.callback_errors,
                                         self.protocol_errors, self.error_frames, self.last_error,
                                         self.receiver_alive, died),)


Counts = tuple[int, int, int]  # error frames, receive errors, callback errors


def link_counts(health: NetworkHealth) -> dict[str, Counts]:
    """Per bus name, the counts `raise_for` compares with at the next check."""
    return {link.name: (link.error_frames, link.receive_errors, link.callback_errors) for link in health._links("")}


def raise_for(health: NetworkHealth, checked: dict[str, Counts], max_heartbeat_age_s: float, died: str) -> None:
    """Raise BusError for link trouble since the counts `checked` (per bus, `link_counts`), naming the bus when
    there are several, else the first node fault."""
    links = health._links(died)
    named = len(links) > 1
    for link in links:
        if not link.alive:
            of = f" of bus {link.name}" if named else ""
            raise BusError(f"the CAN receive thread{of} is not running ({link.died or 'it stopped'}); "
                           "no frame is read. Fix: close and reopen the connection (see the log for the traceback)")
    news = [(link, [n - b for n, b in zip((link.error_frames, link.receive_errors, link.callback_errors),
                                          checked.get(link.name, (0, 0, 0)), strict=True)]) for link in links]
    for link, new in news:
        on, of = (f" on bus {link.name}", f" of bus {link.name}") if named else ("", "")
        if new[0]:
            raise BusError(f"{new[0]} CAN error frames{on} since the last check ({link.error_frames} in all; last: "
                           f"{link.last_error}). Fix: check the bus termination, wiring, bit rate and bus load{of}")
    for link, new in news:
        on, of = (f" of bus {link.name}", f" of bus {link.name}") if named else ("", "")
        if new[1]:
            raise BusError(f"receiving from the CAN interface{on} failed {new[1]} times since the last check "
                           f"(last: {link.last_error}). Fix: check the adapter{of}, its cable and its driver")
    for link, new in news:
        on = f" on bus {link.name}" if named else ""
        if new[2]:
            raise BusError(f"{new[2]} frame handlers failed{on} since the last check (last: {link.last_error}); "
                           "the readings may be incomplete. Fix: see the log for the traceback")
    faults = health.node_faults(max_heartbeat_age_s)
    if faults:
        raise faults[0]


def nodes_well(heartbeat_ns: Iterable[int], emcy_active: Iterable[bool], drive_states: Iterable[DeviceState | None],
               max_heartbeat_age_s: float) -> bool:
    """True only if `NetworkHealth.node_faults` would find nothing: every node heard within the age (never
    heard: not well), no EMCY active, no drive in a fault state; from the raw times, with no snapshot."""
    oldest = min(heartbeat_ns, default=NEVER)
    if oldest == NEVER or (time.monotonic_ns() - oldest) / 1e9 > max_heartbeat_age_s:
        return False
    return not any(emcy_active) and not any(state is not None and state.fault for state in drive_states)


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


def nmt_state(code: int | None) -> cp.NMTState | None:
    """The NMT state of a heartbeat's code (None: none yet, or not a state)."""
    if code is None:
        return None
    try:
        return cp.NMTState(code)
    except ValueError:
        return None
