"""`FastSlcanBus`: python-can's slcan interface with a chunked reader, for 500 Hz over a serial CAN adapter.

python-can's `slcanBus` reads the serial port one byte per `read(1)` call: about 3 µs per byte, ~0.3 ms for
the six encoder TPDOs of one SYNC. This subclass changes `_read`: it takes everything the port holds in one
call and hands out one line at a time (~25 µs for the same six frames; benchmarks/bench_can.py). It also
changes `_write`: python-can follows every frame with `flush()`, a `tcdrain()` that blocks until the other end
has taken the bytes (a millisecond and more when the adapter or the simulator is busy); the kernel keeps the
frames in order without it. And it writes with `os.write` on the non-blocking port, waiting in `select` only
when the kernel has no room: pyserial selects after every write, and on a pty that select can sleep for 2-4 ms
behind the kernel's tty buffer worker (seen with ftrace in the loop benchmark). `send_frames` writes several
frames at once (the six set-points of a cycle) and `recv_frames` hands out every frame the port holds, both
without a `can.Message` per frame, in python-can's wire encoding: `drivers.can.bus_network.BusNetwork` uses them
on its hot paths (a Message and `BusABC.recv` cost ~4 µs a frame, 12 frames a cycle at 500 Hz).
Wire protocol, constructor arguments and behaviour are python-can's. Registered as the python-can interface
`stewart_slcan` (entry point), so `can.Bus(interface="stewart_slcan", channel=PORT, bitrate=...)` works.
"""

from __future__ import annotations

import binascii
import os
import select
import time
from collections.abc import Sequence

import can
import serial
from can.interfaces.slcan import slcanBus

READ_CHUNK = 65536  # bytes taken from the port at most per read


class FastSlcanBus(slcanBus):
    """python-can's slcan bus with a chunked serial reader; same arguments as `can.interfaces.slcan.slcanBus`."""

    def _pop_line(self) -> str | None:
        buf = self._buffer
        cr, bel = buf.find(b"\r"), buf.find(b"\a")
        end = cr if bel < 0 or 0 <= cr < bel else bel
        if end < 0:
            return None
        line = buf[:end + 1].decode("ascii", "replace")
        del buf[:end + 1]
        return line

    def send_frames(self, frames: Sequence[tuple[int, bytes]], remote: bool = False,
                    timeout: float | None = None) -> None:
        """Send classic 11-bit frames (CAN id, up to 8 data bytes), in order, in one write to the port.

        The lines are what `slcanBus.send` writes for the same frames through `can.Message`: t with the data in
        upper-case hex, or r with length 0 for a remote frame (a Message drops a remote frame's data).
        """
        port = self.serialPortOrig
        if timeout != port.write_timeout:
            port.write_timeout = timeout
        lines = []
        end = self.LINE_TERMINATOR
        for can_id, data in frames:
            if not 0 <= can_id <= 0x7FF or len(data) > 8:
                raise ValueError(f"CAN id 0x{can_id:X} with {len(data)} data bytes: not a classic 11-bit frame")
            lines.append(b"r%03X0%s" % (can_id, end) if remote
                         else b"t%03X%d%s%s" % (can_id, len(data), binascii.hexlify(data).upper(), end))
        self._write_bytes(b"".join(lines))

    bad_lines = 0  # lines `recv_frames` could not read (dropped, the frames around them kept)
    last_bad_line = ""

    def recv_frames(self, timeout: float | None) -> list[tuple[int, bytearray, bool, float]]:
        """Every frame the port holds now, waiting up to `timeout` s for the first: (CAN id, data, remote,
        time.time() when read). Lines other than t/T/r/R (CAN FD, replies) go through python-can's parser. A
        frame line that cannot be read, or that carries fewer data bytes than its length says (python-can would
        hand out the short frame), is counted in `bad_lines` and skipped; the frames around it are kept."""
        frames: list[tuple[int, bytearray, bool, float]] = []
        line = self._read(timeout)
        now = time.time()
        while line is not None:
            try:
                frame = self._parse(line, now)
            except (ValueError, IndexError):
                self.bad_lines += 1
                self.last_bad_line = line
            else:
                if frame is not None:
                    frames.append(frame)
            line = self._pop_line()
        return frames

    def _parse(self, line: str, now: float) -> tuple[int, bytearray, bool, float] | None:
        kind = line[:1]
        if kind in ("t", "r", "T", "R"):
            id_end = 4 if kind in ("t", "r") else 9
            length = int(line[id_end])
            remote = kind in ("r", "R")
            data = bytearray() if remote else bytearray.fromhex(line[id_end + 1:id_end + 1 + 2 * length])
            if len(data) != (0 if remote else length):
                raise ValueError(f"{length} data bytes announced, {len(data)} sent")
            return int(line[1:id_end], 16), data, remote, now
        while self._queue.qsize():  # lines python-can's own calls left there (`get_version`): not this one
            self._queue.get_nowait()
        self._queue.put_nowait(line)  # python-can's parser takes it from there
        msg, _ = self._recv_internal(0)
        return None if msg is None else (msg.arbitration_id, msg.data, msg.is_remote_frame, msg.timestamp)

    def _write(self, string: str) -> None:
        """Hand one command line to the port without waiting for it to drain."""
        self._write_bytes(string.encode() + self.LINE_TERMINATOR)

    def _write_bytes(self, data: bytes) -> None:
        port = self.serialPortOrig
        fd = getattr(port, "fd", None)
        try:
            if fd is None:  # a URL port (socket://, loop://): pyserial's own write
                port.write(data)
                return
            view = memoryview(data)
            while view:  # the port is non-blocking: wait for room only when the kernel has none
                try:
                    view = view[os.write(fd, view):]
                except BlockingIOError:
                    if not select.select([], [fd], [], port.write_timeout)[1]:
                        raise serial.SerialTimeoutException("write timeout") from None
        except (OSError, serial.SerialException) as exc:
            raise can.CanOperationError(f"could not write to the serial CAN adapter: {exc}") from exc

    def _read(self, timeout: float | None) -> str | None:
        """The next line from the adapter (terminator included), or None after `timeout` s."""
        line = self._pop_line()
        if line is not None:
            return line
        port = self.serialPortOrig
        deadline = serial.Timeout(timeout)  # type: ignore[arg-type]  # None: wait forever
        fd = getattr(port, "fd", None)
        selected = False
        while fd is not None and not os.get_blocking(fd):  # the non-blocking port: os.read, select when empty
            try:  # (pyserial's read costs ~10 µs more per call)
                chunk = os.read(fd, READ_CHUNK)
            except BlockingIOError:
                chunk = b""
            except OSError as exc:
                raise serial.SerialException(f"read failed: {exc}") from exc
            if chunk:
                self._buffer.extend(chunk)
                line = self._pop_line()
                if line is not None:
                    return line
            elif selected:  # as pyserial says it: ready to read, and nothing there
                raise serial.SerialException("device reports readiness to read but returned no data "
                                             "(device disconnected or multiple access on port?)")
            elif deadline.expired() or not select.select([fd], [], [], deadline.time_left())[0]:
                return None
            selected = not chunk
        while True:  # a URL port (socket://, loop://): pyserial's own read
            waiting = port.in_waiting
            chunk = port.read(waiting if waiting else 1)
            if chunk:
                self._buffer.extend(chunk)
                line = self._pop_line()
                if line is not None:
                    return line
            elif deadline.expired():
                return None
