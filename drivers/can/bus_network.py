"""`BusNetwork`: the shim of `drivers.can.network` on a python-can bus the caller owns, with its receive thread.

It never opens or shuts the bus. Sends are serialised under one lock. The echoes of its own frames that a
bus hands back (python-can's udp_multicast) are dropped on receipt: they are neither logged nor counted as load.
A frame's `is_rx` is not the test: SocketCAN marks every frame made on this host `is_rx=False` (MSG_DONTROUTE),
the frames of another process on vcan0 or can0 among them. A bus with `send_frames` and `recv_frames` (the `stewart_slcan`
adapter) gets a batch of frames in one write and hands over every frame it holds at once, with no
`can.Message` on either path. The receive thread feeds `notify`, logs and counts
bus errors (`receive_errors`, `error_frames`) and never dies silently: `receiver_ok()` turns False and
`receiver_died` says why.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import can

from drivers.can.network import Network

logger = logging.getLogger(__name__)
# python-can buses that hand the sender its own frames back, unmarked: IP multicast loops a datagram to every socket
# of the group on the host, the sender's own too, and all of them send from the same port
ECHOING_BUSES = ("UdpMulticastBus",)
ECHO_WINDOW_S = 1.0  # an own frame's echo comes within this, or it was lost
ECHO_LIMIT = 100_000  # sent frames remembered at most (lost echoes are forgotten after ECHO_WINDOW_S)


class OwnFrames:
    """The frames a network sent on a bus that echoes them: the first received frame equal to one sent within
    ECHO_WINDOW_S is its echo. Sound for CANopen, where every COB-ID has one producer: no other node sends the
    same identifier (the SYNC, our RPDOs, SDO requests and heartbeat)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sent: dict[tuple[int, bytes], deque[float]] = {}
        self._count = 0

    def sent(self, frames: Sequence[tuple[int, bytes]]) -> None:
        now = time.monotonic()
        with self._lock:
            for can_id, data in frames:
                self._sent.setdefault((can_id, bytes(data)), deque()).append(now)
            self._count += len(frames)
            if self._count > ECHO_LIMIT:  # echoes lost on the way: forget the old ones
                for key, times in list(self._sent.items()):
                    while times and now - times[0] > ECHO_WINDOW_S:
                        times.popleft()
                    if not times:
                        del self._sent[key]
                self._count = sum(len(t) for t in self._sent.values())

    def is_echo(self, can_id: int, data: bytes | bytearray) -> bool:
        """Whether a received frame is the echo of one sent (and forget that one)."""
        now = time.monotonic()
        with self._lock:
            times = self._sent.get((can_id, bytes(data)))
            while times and now - times[0] > ECHO_WINDOW_S:
                times.popleft()
                self._count -= 1
            if not times:
                return False
            times.popleft()
            self._count -= 1
            return True


class BusNetwork(Network):
    """A `Network` whose frames go to and come from `bus`; `start()`/`close()` run the receive thread."""

    def __init__(self, bus: can.BusABC, poll_s: float = 0.05, name: str = "") -> None:
        super().__init__()
        self.bus = bus
        self.name = name  # the bus's name in the rig (names the receive thread)
        self._poll_s = poll_s
        self._send_lock = threading.Lock()
        self._send_frames: Callable[[Sequence[tuple[int, bytes]], bool], None] | None = getattr(bus, "send_frames", None)
        self._recv_frames: Callable[[float], list[tuple[int, bytearray, bool, float]]] | None = getattr(
            bus, "recv_frames", None)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._receive_errors = 0
        self._error_frames = 0
        self._receiver_died = ""
        # frames of ours that such a bus hands back are not received frames: not logged, not counted as load
        self._own = OwnFrames() if type(bus).__name__ in ECHOING_BUSES else None

    # --- sending ----------------------------------------------------------------------------------------

    def send_message(self, can_id: int, data: bytes | bytearray | Sequence[int], remote: bool = False) -> None:
        """Send one frame on the bus (thread safe); raises can.CanError if the interface refuses it."""
        self.send_messages([(can_id, bytes(data))], remote)

    def send_messages(self, frames: Sequence[tuple[int, bytes]], remote: bool = False) -> None:
        """Send frames back to back, in order (thread safe); raises can.CanError if the interface refuses one.

        A bus with `send_frames` (the `stewart_slcan` adapter) gets them in one write: one system call and one
        hand-over of the interpreter lock per batch instead of one per frame, which is what a 500 Hz loop in
        Python pays for. Other buses get them one `send` at a time.
        """
        if self._send_frames is not None:
            try:
                with self._send_lock:
                    self._send_frames(frames, remote)
                    self._tap_sent(frames, remote)
            except ValueError as error:  # not a classic 11-bit frame: refused before anything is written
                raise can.CanError(str(error)) from error
        else:
            messages = [can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
                        for can_id, data in frames]
            with self._send_lock:
                if self._own is not None:
                    self._own.sent(frames)
                for msg in messages:
                    self.bus.send(msg)
                self._tap_sent(frames, remote)

    def _tap_sent(self, frames: Sequence[tuple[int, bytes]], remote: bool) -> None:
        """The taps see sent frames under the send lock: in the order they went out, whichever thread sent them
        (a CiA 408 drive's RPDO goes out from the loop and from a command's thread alike)."""
        if self._taps:
            self._tap_frames("tx", [(can_id, b"") for can_id, _ in frames] if remote else frames)  # remote: no data

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> can.CyclicSendTaskABC:
        """Let the bus send a frame every `period` s (canopen compatibility, e.g. node guarding)."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        task = self.bus.send_periodic(msg, period)
        assert isinstance(task, can.CyclicSendTaskABC)
        return task

    # --- receive thread ---------------------------------------------------------------------------------

    def start_receiving(self) -> None:
        """Start the receive thread (idempotent)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._receiver_died = ""
            name = f"can-legnetwork-{self.name}-rx" if self.name else "can-legnetwork-rx"
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    def stop_receiving(self) -> None:
        """Stop and join the receive thread; the bus stays open (it belongs to the caller)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def receiver_ok(self) -> bool:
        """False once the receive thread died (or stopped without being asked to)."""
        thread = self._thread
        return not self._receiver_died and (thread is None or thread.is_alive() or self._stop.is_set())

    @property
    def receiver_died(self) -> str:
        """Why the receive thread died ("" while it lives)."""
        return self._receiver_died

    def _run(self) -> None:
        try:
            self._receive_loop()
        except BaseException as exc:  # never die silently: check_health() reports it from now on
            logger.exception("the CAN receive thread died; check_health() reports it")
            self._receiver_died = repr(exc)  # after the log: whoever sees it dead finds the reason logged

    def _receive_loop(self) -> None:
        if self._recv_frames is not None and not self.bus.filters:
            self._receive_frames_loop(self._recv_frames)
            return
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=self._poll_s)
            except Exception as exc:
                self._receive_failed(exc)
                continue
            if msg is None or msg.is_remote_frame:
                continue
            if self._own is not None and self._own.is_echo(msg.arbitration_id, msg.data):
                continue
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            self.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _receive_frames_loop(self, recv_frames: Callable[[float], list[tuple[int, bytearray, bool, float]]]) -> None:
        """`_receive_loop` for a bus that hands over every frame it holds at once (no error frames: slcan).

        Filters set on the bus after the thread started are not applied here (the slower path applies them)."""
        bad_lines = already = getattr(self.bus, "bad_lines", 0)  # counted by an earlier receive thread
        while not self._stop.is_set():
            try:
                frames = recv_frames(self._poll_s)
            except Exception as exc:
                self._receive_failed(exc)
                continue
            unreadable = getattr(self.bus, "bad_lines", 0)
            if unreadable != bad_lines:  # counted before the frames around them reach anyone
                warn = bad_lines == already or unreadable // 1000 != bad_lines // 1000  # the first, then per 1000
                self._receive_errors += unreadable - bad_lines
                bad_lines = unreadable
                self._last_error = (f"unreadable line from the CAN adapter: {getattr(self.bus, 'last_bad_line', '')!r} "
                                    f"({bad_lines} so far)")
                if warn:
                    logger.warning("%s; the frames around it were kept", self._last_error)
            for can_id, data, remote, timestamp in frames:
                if not remote:
                    self.notify(can_id, data, timestamp)

    def _receive_failed(self, exc: Exception) -> None:
        self._receive_errors += 1
        self._last_error = repr(exc)
        logger.exception("receiving from the CAN bus failed (%d errors so far)", self._receive_errors)
        self._stop.wait(0.05)

    def _on_error_frame(self, msg: can.Message) -> None:
        self._error_frames += 1
        self._last_error = f"CAN error frame (id 0x{msg.arbitration_id:X}, data {bytes(msg.data).hex() or '-'})"
        if self._error_frames == 1 or self._error_frames % 1000 == 0:
            logger.warning("%s; %d error frames so far", self._last_error, self._error_frames)
