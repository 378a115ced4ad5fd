"""`SimNetwork`: the device side of the one network shim (`drivers.can.network.Network`, protocol-level).

The emulated nodes (canopen `LocalNode`s and the cyclic handlers of sim_backend) subscribe on it by CAN id;
what they send is queued for the bus hub, and periodic frames (heartbeats) are sent by `LegNodes.tick`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from drivers.can.network import Network


class PeriodicTask:
    """A frame the node set sends every `period_s` (canopen's send_periodic, driven by `LegNodes.tick`)."""

    def __init__(self, owner: SimNetwork, can_id: int, data: bytes, period_s: float, now_ns: int) -> None:
        self.owner = owner
        self.can_id = can_id
        self.data = bytes(data)
        self.period_ns = max(1, int(period_s * 1e9))
        self.due_ns = now_ns + self.period_ns

    def update(self, data: bytes | list[int]) -> None:
        """New payload from the next period on."""
        self.data = bytes(data)

    def stop(self) -> None:
        """Stop sending."""
        if self in self.owner.periodic:
            self.owner.periodic.remove(self)


class SimNetwork(Network):
    """The network object the emulated nodes talk to: routes frames by id, queues what they send."""

    def __init__(self, queue: Callable[[int, bytes], None], clock: Callable[[], int]) -> None:
        super().__init__()
        self.periodic: list[PeriodicTask] = []
        self._queue = queue
        self._clock = clock

    def send_message(self, can_id: int, data: bytes | bytearray | Sequence[int], remote: bool = False) -> None:
        """Queue a frame for the bus."""
        self._queue(can_id, bytes(data))

    def send_periodic(self, can_id: int, data: bytes | list[int], period: float,
                      remote: bool = False) -> PeriodicTask:
        """Register a periodic frame (heartbeats)."""
        task = PeriodicTask(self, can_id, bytes(data), period, self._clock())
        self.periodic.append(task)
        return task

    def due(self, now_ns: int) -> list[PeriodicTask]:
        """The periodic tasks due at `now_ns`, each moved on to its next period."""
        out = []
        for task in list(self.periodic):
            if now_ns >= task.due_ns:
                task.due_ns += task.period_ns * max(1, (now_ns - task.due_ns) // task.period_ns + 1)
                out.append(task)
        return out
