"""The one CAN network shim of the project: a bus plus subscribers, routed by CAN id (canopen `Network` shape).

Protocol-level, like `drivers.canopen.protocol`: it knows no node, encoder or drive. The host's `LegNetwork`
(through `drivers.can.multi_bus.MultiBusNetwork`, a `drivers.can.bus_network.BusNetwork` per bus) and the
simulator's `SimNetwork` both subclass it, and canopen's `RemoteNode`/`LocalNode`/`NmtMaster` accept either as
their network object. The points to override are
`send_message` and `send_periodic` (where frames go) and, for a receiver, who calls `notify`. Frame taps
(`add_frame_tap`) see every frame received here; a sender hands them what it sent with `_tap("tx", ...)`.

Errors in callbacks are counted and logged, never raised into the caller: a `ProtocolError` or
`FrameError` (a frame that does not fit the protocol) as a warning, anything else with `logger.exception`.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

from drivers.errors import FrameError, ProtocolError

logger = logging.getLogger(__name__)

# About a second of a saturated 1 Mbit/s bus (the kernel charges ~770 bytes per CAN frame); the default, 278
# frames, is 46 ms of this protocol at 500 Hz (12 frames per cycle to the controller).
RECEIVE_BUFFER_BYTES = 8 * 1024 * 1024

Callback = Callable[[int, bytearray, float], None]  # (CAN id, data, timestamp s)
FrameTap = Callable[[str, int, bytes, int], None]  # (direction "rx"/"tx", CAN id, data, time.monotonic_ns())


class Network:
    """Subscribers by CAN id and the counters of what went wrong in them; subclasses say where frames go."""

    def __init__(self) -> None:
        self._subscribers: dict[int, list[Callback]] = {}
        self._frames = 0
        self._callback_errors = 0
        self._protocol_errors = 0
        self._last_error = ""
        self._taps: list[FrameTap] = []

    def subscribe(self, can_id: int, callback: Callback) -> None:
        """Call `callback(can_id, data, timestamp)` for every frame with this CAN id."""
        self._subscribers[can_id] = [*self._subscribers.get(can_id, []), callback]

    def unsubscribe(self, can_id: int, callback: Callback | None = None) -> None:
        """Stop calling `callback` (or every callback, if None) for this CAN id."""
        if callback is None:
            self._subscribers.pop(can_id, None)
        else:
            self._subscribers[can_id] = [c for c in self._subscribers.get(can_id, []) if c != callback]

    def add_frame_tap(self, tap: FrameTap) -> None:
        """Also hand every received and sent frame to `tap` (a logger); it must not block."""
        self._taps = [*self._taps, tap]

    def _tap(self, direction: str, can_id: int, data: bytes | bytearray) -> None:
        now = time.monotonic_ns()
        for tap in self._taps:
            try:
                tap(direction, can_id, bytes(data), now)
            except Exception as exc:
                self._record_error(exc)
                logger.exception("frame tap %r failed", tap)

    def _tap_frames(self, direction: str, frames: Sequence[tuple[int, bytes]]) -> None:
        """`_tap` for a batch sent at once (one time for all; a cycle's SYNC and set-points)."""
        now = time.monotonic_ns()
        for tap in self._taps:
            for can_id, data in frames:
                try:
                    tap(direction, can_id, bytes(data), now)
                except Exception as exc:
                    self._record_error(exc)
                    logger.exception("frame tap %r failed", tap)

    def remove_frame_tap(self, tap: FrameTap) -> None:
        """Stop handing frames to `tap`."""
        self._taps = [t for t in self._taps if t != tap]

    def notify(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """Feed one received frame to its subscribers; errors are logged and counted, never raised."""
        self._frames += 1
        if self._taps:
            self._tap("rx", can_id, data)
        callbacks = self._subscribers.get(can_id)
        if not callbacks:
            return
        for callback in callbacks:
            try:
                callback(can_id, bytearray(data), timestamp)
            except (ProtocolError, FrameError) as exc:
                self._protocol_errors += 1
                self._last_error = str(exc)
                logger.warning("frame 0x%03X rejected: %s", can_id, exc)
            except Exception as exc:
                self._record_error(exc)
                logger.exception("callback %r for CAN id 0x%03X failed", callback, can_id)

    def _record_error(self, exc: BaseException) -> None:
        self._callback_errors += 1
        self._last_error = repr(exc)

    def send_message(self, can_id: int, data: bytes | bytearray | Sequence[int], remote: bool = False) -> None:
        """Send one frame; a subclass says where it goes."""
        raise NotImplementedError(f"{type(self).__name__} must implement send_message")

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> Any:
        """Send a frame every `period` s (canopen's heartbeat producer uses it); a subclass says how."""
        raise NotImplementedError(f"{type(self).__name__} must implement send_periodic")

    def check(self) -> None:
        """canopen compatibility: errors are counted, not stored for raising, so there is nothing to raise."""


def enlarge_receive_buffer(bus: Any, size: int = RECEIVE_BUFFER_BYTES) -> int | None:
    """Give a SocketCAN bus's socket a receive buffer of `size` bytes, so that frames wait in the kernel while
    this process is paused rather than being dropped (an EMCY among them). Beyond `net.core.rmem_max` as root
    (SO_RCVBUFFORCE), else up to it, with a warning that says how to raise it. Returns the size the kernel
    granted (bytes, as it counts them: twice what it was asked), or None for a bus without a socket (slcan,
    virtual)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for option in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN
            continue
    granted = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    if granted < size:
        logger.warning("the CAN socket's receive buffer is %d kB, not %d kB: frames that arrive while this "
                       "process is paused may be dropped. Fix: run as root, or sysctl -w net.core.rmem_max=%d",
                       granted // 1024, size // 1024, size)
    return granted
