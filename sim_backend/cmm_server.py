"""The simulated CMM on a pseudo-terminal, answering drivers/cmm/serial_protocol.py.

On `MEAS,<seq>` it answers `ACK`, takes `cmm_time_s` to measure (the platform pose is sampled at the
trigger), then sends one BALL line per tooling ball (CMM frame, with noise) and `END`. Faults injected with
`CMMFaults` corrupt, truncate, delay lines or add garbage / over-long lines to the next measurements.
"""

from __future__ import annotations

import logging
import os
import select
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.cmm import serial_protocol as proto
from sim_backend.ptyserver import PtyServer

logger = logging.getLogger(__name__)

BallSource = Callable[[], dict[str, np.ndarray]]


@dataclass
class CMMFaults:
    """Faults for the next measurements: counts of lines to spoil, and a delay before the ball lines (s)."""

    corrupt: int = 0  # flip one character of the next N ball lines (bad CRC)
    truncate: int = 0  # cut the next N ball lines in half (terminator kept)
    garbage: int = 0  # send N lines of non-protocol bytes before the ball lines
    overlong: int = 0  # send N lines longer than MAX_LINE before the ball lines
    delay_s: float = 0.0  # extra time before the ball lines of every measurement
    notfound: int = 0  # report the next N balls as NOTFOUND


class CMMServer(PtyServer):
    """The CMM emulator; `port` is the pty path to open with `serial_for_url`."""

    def __init__(self, balls: BallSource, measure_time_s: float = 0.3, ident: str = "SIMCMM,0") -> None:
        self._balls = balls
        self.measure_time_s = measure_time_s
        self.ident = ident
        self.faults = CMMFaults()
        self.measurements = 0
        self.bad_commands = 0
        super().__init__("sim-cmm")
        self._lock = threading.Lock()
        self._buf = bytearray()

    def inject(self, **faults: float) -> None:
        """Set fault counters/delay (see CMMFaults), e.g. `inject(corrupt=1)`."""
        with self._lock:
            for key, value in faults.items():
                if not hasattr(self.faults, key):
                    raise ValueError(f"unknown CMM fault {key!r}; choose from {list(vars(self.faults))}")
                setattr(self.faults, key, type(getattr(self.faults, key))(value))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                view = view[os.write(self.master_fd, view):]
            except BlockingIOError:
                select.select([], [self.master_fd], [], 0.05)
            except OSError:
                return

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master_fd, self._wake_r], [], [])
                if self._wake_r in ready:
                    return
                chunk = os.read(self.master_fd, 1024)
            except OSError:
                if self._stop.wait(0.05):
                    return
                continue
            self._buf.extend(chunk)
            while (nl := self._buf.find(b"\n")) >= 0:
                line = bytes(self._buf[:nl + 1])
                del self._buf[:nl + 1]
                self._handle(line)
            if len(self._buf) > proto.MAX_LINE:
                self._buf.clear()
                self.bad_commands += 1

    def _handle(self, line: bytes) -> None:
        try:
            fields = proto.parse_line(line)
        except proto.LineError as exc:
            self.bad_commands += 1
            logger.info("sim CMM ignored a bad command: %s", exc)
            return
        if fields[0] == "IDN":
            n = len(self._balls())
            self._write(proto.format_line(["IDN", *self.ident.split(","), str(n)]))
        elif fields[0] == "MEAS" and len(fields) == 2 and fields[1].isdigit():
            self._measure(int(fields[1]))
        else:
            self.bad_commands += 1
            self._write(proto.format_line(["ERR", fields[1] if len(fields) > 1 and fields[1].isdigit() else "0",
                                           "BADCMD", "unknown command"]))

    def _measure(self, seq: int) -> None:
        self._write(proto.format_line(["ACK", str(seq)]))
        balls = self._balls()  # the pose at the trigger
        with self._lock:
            faults = CMMFaults(**vars(self.faults))
        if self._stop.wait(self.measure_time_s + faults.delay_s):
            return
        out = bytearray()
        for _ in range(faults.garbage):
            out += b"\x00\xff#garbage!\xfe\r\n"
        for _ in range(faults.overlong):
            out += b"$" + b"X" * (2 * proto.MAX_LINE) + b"\r\n"
        used = CMMFaults()
        for ball_id, xyz in balls.items():
            status = "OK"
            if used.notfound < faults.notfound:
                used.notfound += 1
                status = "NOTFOUND"
            line = proto.format_ball(proto.BallRecord(seq, ball_id, (float(xyz[0]), float(xyz[1]), float(xyz[2])),
                                                      status))
            if used.corrupt < faults.corrupt:
                used.corrupt += 1
                k = line.index(b",", 6) + 2
                line = line[:k] + (b"7" if line[k:k + 1] != b"7" else b"3") + line[k + 1:]
            elif used.truncate < faults.truncate:
                used.truncate += 1
                line = line[:len(line) // 2] + b"\r\n"
            out += line
        out += proto.format_line(["END", str(seq), str(len(balls)), "OK"])
        with self._lock:
            for key in ("corrupt", "truncate", "garbage", "overlong", "notfound"):
                setattr(self.faults, key, max(0, getattr(self.faults, key) - getattr(used, key)
                                              if key in ("corrupt", "truncate", "notfound")
                                              else getattr(self.faults, key) - getattr(faults, key)))
            self.measurements += 1
        self._write(bytes(out))
