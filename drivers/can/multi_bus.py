"""`MultiBusNetwork`: one network shim over one or more python-can buses the caller owns, each with its own
`BusNetwork` (receive thread, send lock, counters) and one table of subscribers for all.

Frames received on any bus reach the same subscribers (a node's CAN ids are unique across the rig). A frame
sent goes to the buses `routes[can_id]` names (indices into the buses): a node's SDO and RPDOs to its bus;
SYNC, NMT and the controller's heartbeat to every bus, one bus after the other in the same call (the loop's
SYNC goes out on every bus in its cycle). Without routes, every frame goes to every bus. With one bus,
everything is that bus's `BusNetwork`, as before. A send that fails on one bus is tried on the others first,
then raised as a `can.CanOperationError` that names the bus.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can

from drivers.can.bus_network import BusNetwork
from drivers.can.network import FrameTap, Network

CAN_IDS = 0x800  # 11-bit ids


@dataclass(frozen=True)
class LinkHealth:
    """The receive side of one bus: frames, errors, whether its receive thread runs (and why not)."""

    name: str
    frames: int
    receive_errors: int
    callback_errors: int
    protocol_errors: int
    error_frames: int
    last_error: str
    alive: bool
    died: str


class MultiBusNetwork(Network):
    """Subscribers shared by the `BusNetwork` of each bus in `buses`; frames sent go where `routes` says."""

    def __init__(self, buses: Sequence[can.BusABC], names: Sequence[str] = (), poll_s: float = 0.05,
                 routes: Sequence[tuple[int, ...]] | None = None) -> None:
        super().__init__()
        if not buses:
            raise ValueError("need at least one CAN bus")
        names = tuple(names) or tuple(f"bus{k}" for k in range(len(buses)))
        if len(names) != len(buses):
            raise ValueError(f"{len(buses)} buses but {len(names)} names")
        self.links = tuple(BusNetwork(bus, poll_s, name if len(buses) > 1 else "")
                           for bus, name in zip(buses, names, strict=True))
        self.names = names
        for link in self.links:
            link._subscribers = self._subscribers  # one table: subscribe/unsubscribe change it in place
        every = tuple(range(len(self.links)))
        self._routes: list[tuple[int, ...]] = list(routes) if routes is not None else [every] * CAN_IDS
        if len(self._routes) != CAN_IDS or any(not r or max(r) >= len(self.links) for r in self._routes):
            raise ValueError(f"routes must name, for each of the {CAN_IDS} CAN ids, buses among 0..{len(buses) - 1}")
        self._single = self.links[0] if len(self.links) == 1 else None

    @property
    def bus(self) -> can.BusABC:
        """The first bus (the only one of a one-bus rig)."""
        return self.links[0].bus

    @property
    def buses(self) -> tuple[can.BusABC, ...]:
        """Every bus, in the order given."""
        return tuple(link.bus for link in self.links)

    def routes_of(self, can_id: int) -> tuple[str, ...]:
        """The names of the buses a frame with this CAN id goes out on."""
        return tuple(self.names[k] for k in self._routes[can_id & 0x7FF])

    # --- sending ----------------------------------------------------------------------------------------

    def send_message(self, can_id: int, data: bytes | bytearray | Sequence[int], remote: bool = False) -> None:
        """Send one frame on its buses (thread safe); can.CanError if an interface refuses it."""
        self.send_messages([(can_id, bytes(data))], remote)

    def send_messages(self, frames: Sequence[tuple[int, bytes]], remote: bool = False) -> None:
        """Send frames in order, each on its buses (one batch per bus: see `BusNetwork.send_messages`)."""
        single = self._single
        if single is not None:
            single.send_messages(frames, remote)
            return
        batches: list[list[tuple[int, bytes]]] = [[] for _ in self.links]
        routes = self._routes
        for frame in frames:
            for k in routes[frame[0] & 0x7FF]:
                batches[k].append(frame)
        failed: tuple[str, can.CanError] | None = None
        for link, batch in zip(self.links, batches, strict=True):
            if batch:
                try:
                    link.send_messages(batch, remote)
                except can.CanError as refused:  # the other buses still get theirs
                    failed = failed or (link.name, refused)
        if failed is not None:
            name, first = failed
            raise can.CanOperationError(f"CAN bus {name}: {first}") from first

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> Any:
        """A periodic frame on the first bus this CAN id goes to (canopen compatibility)."""
        return self.links[self._routes[can_id & 0x7FF][0]].send_periodic(can_id, data, period, remote)

    # --- receiving --------------------------------------------------------------------------------------

    def notify(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """Feed one frame to the subscribers as if the first bus had received it (tests push frames here)."""
        self.links[0].notify(can_id, data, timestamp)

    def add_frame_tap(self, tap: FrameTap, bus: str | None = None) -> None:
        """Also hand every frame received or sent on `bus` (None: on every bus) to `tap`; it must not block."""
        for link, name in zip(self.links, self.names, strict=True):
            if bus is None or bus == name:
                link.add_frame_tap(tap)
        if bus is not None and bus not in self.names:
            raise ValueError(f"no bus {bus!r}; the buses are {', '.join(self.names)}")

    def remove_frame_tap(self, tap: FrameTap) -> None:
        """Stop handing frames to `tap`, on every bus."""
        for link in self.links:
            link.remove_frame_tap(tap)

    def start_receiving(self) -> None:
        """Start the receive thread of every bus (idempotent)."""
        for link in self.links:
            link.start_receiving()

    def stop_receiving(self) -> None:
        """Stop and join every receive thread; the buses stay open (they belong to the caller)."""
        for link in self.links:
            link.stop_receiving()

    def receiver_ok(self) -> bool:
        """False once a bus's receive thread died."""
        return all(link.receiver_ok() for link in self.links)

    @property
    def receiver_died(self) -> str:
        """Why the first dead receive thread died ("" while all live), naming its bus when there are several."""
        for link in self.links:
            if link.receiver_died:
                return f"bus {link.name}: {link.receiver_died}" if link.name else link.receiver_died
        return ""

    def link_health(self) -> tuple[LinkHealth, ...]:
        """The receive side of each bus, in order."""
        return tuple(LinkHealth(name, link._frames, link._receive_errors, link._callback_errors,
                                link._protocol_errors, link._error_frames, link._last_error, link.receiver_ok(),
                                link.receiver_died) for name, link in zip(self.names, self.links, strict=True))

    def error_counts(self) -> dict[str, tuple[int, int, int]]:
        """Per bus name, (error frames, receive errors, callback errors) now (`drivers.canopen.health.link_counts`)."""
        return {name: (link._error_frames, link._receive_errors, link._callback_errors)
                for name, link in zip(self.names, self.links, strict=True)}
