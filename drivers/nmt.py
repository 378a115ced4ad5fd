"""`NodeManager`: NMT and SDO of the twelve leg nodes, and their heartbeats.

NMT commands and SDO go through the canopen library (`NmtMaster`, one `RemoteNode` per node with the object
dictionaries of drivers/eds/), on the `BusNetwork` as their network object. Heartbeats of the nodes give
their NMT state and age.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import canopen

from drivers import can_protocol as cp
from drivers.bus_network import BusNetwork
from drivers.encoders import NEVER
from drivers.errors import NodeFault, NodeStateError, ProtocolError


class NodeManager:
    """NMT master, SDO client and heartbeat bookkeeping of the nodes `roles` names; see the module docstring."""

    def __init__(self, network: BusNetwork, roles: dict[int, str], *, use_canopen_nodes: bool = True,
                 on_bootup: Callable[[int], None] | None = None) -> None:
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
                node = canopen.RemoteNode(nid, str(cp.eds_path(role)))
                node.associate_network(network)  # type: ignore[arg-type]
                self.nodes[nid] = node

    def close(self) -> None:
        """Detach the canopen nodes."""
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


def _state_name(code: int | None) -> str:
    return "no heartbeat" if code is None else hex(code)
