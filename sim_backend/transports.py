"""The simulated CAN bus and the ways a controller reaches it.

`Hub` is the bus: every station (the emulated nodes, each external link) gets every frame another station
sent, at once, or when its last bit is on the wire if the hub has a `wire` (sim_backend.bus_timing). Links:
- `BusLink(bus)`: a python-can bus the simulator opened (`virtual` in one process, `socketcan` on vcan).
- `SlcanPtyLink()`: a pseudo-terminal that behaves as a serial-line CAN adapter (Lawicel/slcan ASCII:
  `O`/`L`/`C`, `S0`..`S8`, `V`, `N`, `F`, `t`/`T`/`r`/`R` frames). The controller opens it with python-can's
  `slcan` interface exactly as it would a USB adapter. Frames reach the host only while the channel is open
  at the sim's bit rate; a full pty buffer drops frames (counted) instead of blocking the bus.
"""

from __future__ import annotations

import logging
import os
import re
import select
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

import can

from sim_backend.nodes import Frame
from sim_backend.ptyserver import PtyServer

logger = logging.getLogger(__name__)

SLCAN_BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000, "S5": 250_000,
                  "S6": 500_000, "S7": 750_000, "S8": 1_000_000}


class Station(Protocol):
    """Anything on the simulated bus."""

    name: str

    def deliver(self, frames: list[Frame]) -> None:
        """Frames sent by other stations."""


class Wire(Protocol):
    """What keeps the wire's time between the senders and the fan-out (sim_backend.bus_timing.BusTiming)."""

    def offer(self, source: object, frames: list[Frame]) -> None:
        """Frames sent now by `source`; the wire hands them to `Hub.fan_out` when their last bit is on it."""


class Hub:
    """The simulated bus: fans every frame out to all other stations, at once or through its `wire`."""

    def __init__(self) -> None:
        self.stations: tuple[Station, ...] = ()
        self.wire: Wire | None = None  # None: a frame takes no time (the default)

    def attach(self, station: Station) -> None:
        """Put a station on the bus."""
        self.stations = (*self.stations, station)

    def detach(self, station: Station) -> None:
        """Take a station off the bus."""
        self.stations = tuple(s for s in self.stations if s is not station)

    def transmit(self, source: object, frames: list[Frame]) -> None:
        """Send `frames` from `source` to every other station (through the wire, if there is one)."""
        wire = self.wire
        if wire is not None:
            wire.offer(source, frames)
        else:
            self.fan_out(source, frames)

    def fan_out(self, source: object, frames: list[Frame]) -> None:
        """Hand `frames` from `source` to every other station now."""
        for station in self.stations:
            if station is not source:
                try:
                    station.deliver(frames)
                except Exception:
                    logger.exception("station %s failed to take %d frames", station.name, len(frames))


class CallbackStation:
    """A station that hands frames to a function (the emulated nodes)."""

    def __init__(self, name: str, deliver: Callable[[list[Frame]], None]) -> None:
        self.name = name
        self._deliver = deliver

    def deliver(self, frames: list[Frame]) -> None:
        """Pass frames on."""
        self._deliver(frames)


class BusLink:
    """A python-can bus (opened and shut by the simulator) as a station of the hub."""

    def __init__(self, hub: Hub, bus: can.BusABC, name: str = "bus") -> None:
        self.name = name
        self.hub = hub
        self.bus = bus
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-{name}-rx", daemon=True)

    def start(self) -> None:
        """Start forwarding received frames to the hub."""
        self._thread.start()

    def stop(self) -> None:
        """Stop and join the receive thread (the bus stays open)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def deliver(self, frames: list[Frame]) -> None:
        """Send frames from other stations onto the python-can bus."""
        for can_id, data in frames:
            try:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF))
            except can.CanError:
                self.errors += 1
                logger.exception("sim could not send 0x%03X", can_id)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except Exception:
                self.errors += 1
                logger.exception("sim bus receive failed")
                self._stop.wait(0.05)
                continue
            if msg is not None and not msg.is_error_frame and not msg.is_remote_frame:
                self.hub.transmit(self, [(msg.arbitration_id, bytes(msg.data))])


def _encode_slcan(frames: list[Frame]) -> bytes:
    parts = []
    for can_id, data in frames:
        if can_id > 0x7FF:
            parts.append(f"T{can_id:08X}{len(data)}{data.hex().upper()}\r")
        else:
            parts.append(f"t{can_id:03X}{len(data)}{data.hex().upper()}\r")
    return "".join(parts).encode("ascii")


class SlcanPtyLink(PtyServer):
    """A pty that behaves as an slcan serial CAN adapter on the hub; `port` is the path a host opens."""

    def __init__(self, hub: Hub, bitrate: int, name: str = "slcan", max_line: int = 64) -> None:
        self.name = name
        self.hub = hub
        self.bitrate = bitrate
        self.max_line = max_line
        super().__init__(f"sim-{name}-rx")
        self.is_open = False
        self.listen_only = False
        self.host_bitrate: int | None = None
        self.dropped = 0
        self.errors = 0
        self.frames_from_host = 0
        self._buf = bytearray()
        self._write_lock = threading.Lock()

    @property
    def forwarding(self) -> bool:
        """True while frames flow to the host: channel open at the bus's bit rate."""
        return self.is_open and self.host_bitrate in (None, self.bitrate)

    def deliver(self, frames: list[Frame]) -> None:
        """Frames from the bus to the host, as slcan lines (dropped while the channel is closed)."""
        if self.forwarding:
            self._write(_encode_slcan(frames))

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self.master_fd, view)
                except BlockingIOError:
                    self.dropped += 1  # host does not read: drop, as an adapter's full FIFO would
                    return
                except OSError:
                    self.errors += 1
                    return
                view = view[n:]

    def _run(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self.master_fd, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            try:
                chunk = os.read(self.master_fd, 4096)
            except BlockingIOError:
                continue
            except OSError:
                # no host has the pty open (EIO): wait and retry
                if select.select([self._wake_r], [], [], 0.05)[0]:
                    return
                continue
            self._buf.extend(chunk)
            self._process()

    def _process(self) -> None:
        frames: list[Frame] = []
        replies = bytearray()
        while True:
            end = self._buf.find(b"\r")
            if end < 0:
                if len(self._buf) > self.max_line:
                    self._buf.clear()
                    replies += b"\a"
                break
            line = bytes(self._buf[:end]).strip(b"\n")
            del self._buf[:end + 1]
            try:
                reply, frame = self._command(line.decode("ascii"))
            except (ValueError, UnicodeDecodeError, IndexError):
                self.errors += 1
                reply, frame = b"\a", None
            replies += reply
            if frame is not None:
                frames.append(frame)
        if replies:
            self._write(bytes(replies))
        if frames:
            self.frames_from_host += len(frames)
            self.hub.transmit(self, frames)

    def _command(self, line: str) -> tuple[bytes, Frame | None]:
        if not line:
            return b"", None
        c = line[0]
        if c in "tT":
            n = 3 if c == "t" else 8
            can_id = int(line[1:1 + n], 16)
            dlc = int(line[1 + n])
            data = bytes.fromhex(line[2 + n:2 + n + 2 * dlc])
            if dlc > 8 or len(data) != dlc:
                raise ValueError(f"bad frame {line!r}")
            if not self.forwarding or self.listen_only:
                return b"\a", None
            return b"", (can_id, data)
        if c in "rR":
            return b"", None  # remote frames: accepted, not used on this bus
        if c == "O":
            self.is_open, self.listen_only = True, False
            return b"\r", None
        if c == "L":
            self.is_open, self.listen_only = True, True
            return b"\r", None
        if c == "C":
            self.is_open = False
            return b"\r", None
        if c == "S":
            if line not in SLCAN_BITRATES:
                raise ValueError(f"bad bitrate command {line!r}")
            self.host_bitrate = SLCAN_BITRATES[line]
            if self.host_bitrate != self.bitrate:
                logger.warning("slcan host set %d bit/s, the bus runs %d: no frames will pass",
                               self.host_bitrate, self.bitrate)
            return b"\r", None
        if c == "V":
            return b"V1013\r", None
        if c == "v":
            return b"vSTW1\r", None
        if c == "N":
            return b"NSIM1\r", None
        if c == "F":
            return b"F00\r", None
        if c in "sZMmQXWY":
            return b"\r", None
        raise ValueError(f"unknown slcan command {line!r}")


def bus_channels(transport: str, channel: str, channels: Sequence[str], names: Sequence[str]) -> list[str]:
    """The virtual or socketcan channel of each of the buses `names`: `channels` if given (one per bus), else
    `channel` for one bus, and for several `channel`-NAME (virtual) or vcan0, vcan1, ... counted on from
    `channel`'s number (socketcan); ValueError for a count that does not fit."""
    if channels:
        if len(channels) != len(names):
            raise ValueError(f"{len(channels)} channels for the rig's {len(names)} buses ({', '.join(names)}); "
                             "give one per bus")
        return list(channels)
    if len(names) == 1:
        return [channel]
    if transport == "socketcan":
        match = re.fullmatch(r"(.*?)(\d*)", channel)
        assert match is not None
        first = int(match.group(2) or 0)
        return [f"{match.group(1)}{first + k}" for k in range(len(names))]
    return [f"{channel}-{name}" for name in names]
