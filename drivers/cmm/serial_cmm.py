"""Host side of the CMM serial line (protocol: drivers/cmm/serial_protocol.py, docs/cmm-protocol.md).

`CMM(port)` opens `port` with `serial.serial_for_url` (a device path, a pty, `socket://host:port`,
`spy://PATH?file=dump.txt`, ...) or takes an open `serial.SerialBase` that the caller owns.
`measure()` triggers one measurement and returns a `CMMMeasurement`: the tooling balls by id
(`P1..` platform balls, `B1..` base balls) as (3,) arrays in mm in the CMM frame. Every read has a
deadline (CMMTimeout), and so has every write (an instrument that stops reading cannot block the
trigger). Garbage, partial, over-long, bad-checksum and stale lines are dropped and counted in `rejected`
(by reason); they never raise. A measurement that lost ball lines raises CMMError after `retries` more
tries. `available` turns False (with `unavailable_reason`) when the instrument stays silent or its port
fails, and True again with the next good answer.
"""

from __future__ import annotations

import logging
import time
from collections import Counter

import numpy as np
import serial

from drivers.cmm import serial_protocol as proto
from drivers.cmm.measurement import CMMMeasurement, Point
from drivers.errors import CMMError, CMMTimeout

logger = logging.getLogger(__name__)

class CMM:
    """Driver of the coordinate measuring machine on a serial line; see the module docstring."""

    def __init__(self, port: str | serial.SerialBase, timeout_s: float = 5.0,
                 baudrate: int = proto.BAUDRATE, retries: int = 1) -> None:
        self.timeout_s = timeout_s
        self.retries = retries
        self.rejected: Counter[str] = Counter()
        self.available = True  # False after a timeout or a port failure, until the next good answer
        self.unavailable_reason = ""
        self._seq = 0
        self._buf = bytearray()
        self._discarding = False
        self._serial: serial.SerialBase
        if isinstance(port, str):
            try:
                self._serial = serial.serial_for_url(port, baudrate=baudrate, timeout=0.02)
            except (serial.SerialException, ValueError) as exc:
                raise CMMError(f"cannot open CMM port {port!r}: {exc}; check the path/URL and that the CMM "
                               "(or `stewart sim`) is running") from exc
            self._owns = True
        else:
            self._serial = port
            self._owns = False

    def close(self) -> None:
        """Close the port if this driver opened it."""
        if self._owns:
            self._serial.close()

    def __enter__(self) -> CMM:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def rejected_total(self) -> int:
        """All rejected lines so far."""
        return sum(self.rejected.values())

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        logger.warning("CMM line rejected (%s): %s", reason, detail)

    def _readline(self, deadline: float) -> bytes | None:
        """The next complete line (without limits checked by parse_line), or None at the deadline."""
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl + 1])
                del self._buf[:nl + 1]
                if self._discarding:
                    self._discarding = False
                    continue
                return line
            if len(self._buf) > proto.MAX_LINE:
                if not self._discarding:
                    self._reject("too_long", f"{len(self._buf)} bytes without a line end")
                self._discarding = True
                self._buf.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._serial.timeout = min(remaining, 0.05)
            try:
                chunk = self._serial.read(max(1, getattr(self._serial, "in_waiting", 1)))
            except (serial.SerialException, OSError) as exc:
                raise self._unavailable(CMMError(f"reading the CMM port failed: {exc}; check the cable / that "
                                                 "the CMM runs")) from exc
            self._buf.extend(chunk)

    def _unavailable(self, error: CMMError) -> CMMError:
        self.available = False
        self.unavailable_reason = str(error)
        return error

    def _answered(self) -> None:
        self.available = True
        self.unavailable_reason = ""

    def _send(self, fields: list[str]) -> None:
        # bounded: a port whose far end stops reading fills up, and a plain write (or tcdrain) then waits forever
        self._serial.write_timeout = self.timeout_s
        try:
            self._serial.write(proto.format_line(fields))
        except (serial.SerialException, OSError) as exc:
            raise self._unavailable(CMMError(f"writing to the CMM port failed: {exc}; is the CMM on and "
                                             "reading its line?")) from exc

    def _next_fields(self, deadline: float) -> list[str] | None:
        while True:
            line = self._readline(deadline)
            if line is None:
                return None
            try:
                return proto.parse_line(line)
            except proto.LineError as exc:
                self._reject(exc.reason, str(exc))

    def identify(self, timeout_s: float | None = None) -> str:
        """The CMM's IDN answer ("model,serial,balls")."""
        self._send(["IDN"])
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            fields = self._next_fields(deadline)
            if fields is None:
                raise self._unavailable(CMMTimeout(f"no IDN answer within {timeout_s or self.timeout_s} s; is "
                                                   "the CMM on this port?"))
            if fields[0] == "IDN":
                self._answered()
                return ",".join(fields[1:])
            self._reject("unexpected", f"{fields!r} while waiting for IDN")

    def measure(self, timeout_s: float | None = None) -> CMMMeasurement:
        """Trigger a measurement and return its balls (mm, CMM frame); CMMTimeout/CMMError after the retries."""
        error: CMMError | None = None
        for _ in range(self.retries + 1):
            try:
                measurement = self._measure_once(timeout_s or self.timeout_s)
                self._answered()
                return measurement
            except CMMTimeout as exc:
                raise self._unavailable(exc) from None
            except CMMError as exc:
                error = exc
                logger.warning("CMM measurement failed (%s), retrying", exc)
        assert error is not None
        raise error

    def _measure_once(self, timeout_s: float) -> CMMMeasurement:
        self._seq = (self._seq + 1) % 65536
        seq = self._seq
        rejected_before = self.rejected_total
        started = time.monotonic_ns()
        self._send(["MEAS", str(seq)])
        deadline = time.monotonic() + timeout_s
        balls: dict[str, Point] = {}
        status: dict[str, str] = {}
        missing: list[str] = []
        while True:
            fields = self._next_fields(deadline)
            if fields is None:
                raise CMMTimeout(f"measurement {seq} not finished within {timeout_s} s "
                                 f"({len(status)} ball lines so far); check the CMM, or raise timeout_s")
            kind = fields[0]
            try:
                if kind == "BALL":
                    rec = proto.parse_ball(fields)
                    if rec.seq != seq:
                        self._reject("stale", f"ball line of measurement {rec.seq}, expected {seq}")
                        continue
                    status[rec.ball] = rec.status
                    if rec.status == "NOTFOUND":
                        missing.append(rec.ball)
                    else:
                        balls[rec.ball] = np.array(rec.xyz)
                elif kind == "ACK":
                    if proto.parse_seq(fields, "ACK", 2) != seq:
                        self._reject("stale", f"ACK of another measurement: {fields!r}")
                elif kind == "ERR":
                    if proto.parse_seq(fields, "ERR", 4) == seq:
                        raise CMMError(f"CMM error {fields[2]}: {fields[3]} (measurement {seq})")
                    self._reject("stale", f"ERR of another measurement: {fields!r}")
                elif kind == "END":
                    if proto.parse_seq(fields, "END", 4) != seq:
                        self._reject("stale", f"END of another measurement: {fields!r}")
                        continue
                    count = int(fields[2]) if fields[2].isdigit() else -1
                    lost = self.rejected_total - rejected_before
                    if fields[3] != "OK":
                        raise CMMError(f"CMM ended measurement {seq} with status {fields[3]}")
                    if count != len(status):
                        raise CMMError(f"measurement {seq}: CMM sent {count} ball lines, {len(status)} usable "
                                       f"({lost} lines rejected); the line is noisy, check the cable")
                    return CMMMeasurement(seq, balls, status, tuple(missing), started, time.monotonic_ns(), lost)
                else:
                    self._reject("unexpected", f"{fields!r}")
            except proto.LineError as exc:
                self._reject(exc.reason, str(exc))
