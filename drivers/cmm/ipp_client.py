"""The I++ DME client's TCP session: one transaction at a time, with a deadline on every read and write.

`IppSession.open_url("ipp://HOST[:PORT][?log=WIRE.txt]")` connects (port 1294 by default; `log` writes the wire
transcript, one line per line sent `>` or received `<`, with the time in s). `call("PtMeas(...)")` sends one
command under a fresh tag and returns the bodies of its `#` data lines once `%` has come:

- tags 00001..99999 (E0001..E9999 for the fast-queue methods) are never reused while a transaction of that
  tag may still answer; the next command goes out only when the previous one is complete (so after its ack);
- `!` ends the transaction and raises CMMServerError with severity, number, method and text; a `%` that a
  server sends after its `!` is tolerated (counted in `tolerated`);
- `E0000` lines are the server's own: errors go to `events` (and the log), data is ignored;
- a malformed line, a line of an unknown tag, data before the ack: CMMProtocolError quoting the line, and the
  session is `broken` (no further command is sent on it).

`end()` ends the session on every path: an aborted transaction gets AbortE, an error state ClearAllErrors, and
then EndSession, each with a short deadline; `close()` calls it and shuts the socket.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import Counter
from typing import TextIO
from urllib.parse import parse_qs, urlsplit

from drivers.cmm import ipp_protocol as proto
from drivers.errors import CMMError, CMMProtocolError, CMMServerError, CMMTimeout

logger = logging.getLogger(__name__)


def parse_ipp_url(url: str) -> tuple[str, int, str | None]:
    """(host, port, transcript path or None) of `ipp://HOST[:PORT][?log=FILE]`; ValueError with the fix."""
    parts = urlsplit(url)
    query = parse_qs(parts.query)
    unknown = sorted(set(query) - {"log"})
    if parts.scheme != "ipp" or not parts.hostname or unknown:
        raise ValueError(f"{url!r} is not an I++ URL. Fix: write ipp://HOST:PORT (port 1294 by default), "
                         "optionally ?log=WIRE.txt")
    try:
        port = parts.port or proto.DEFAULT_PORT
    except ValueError:
        raise ValueError(f"{url!r}: the port is not a number within 1..65535. Fix: write ipp://HOST:PORT") from None
    return parts.hostname, port, query.get("log", [None])[0]


class IppSession:
    """One connection to an I++ server; see the module docstring."""

    def __init__(self, sock: socket.socket, where: str, timeout_s: float = 10.0,
                 transcript: TextIO | None = None) -> None:
        self.where = where
        self.timeout_s = timeout_s
        self.events: list[proto.ServerError] = []
        self.tolerated: Counter[str] = Counter()
        self.broken = ""  # why no further command may be sent
        self.needs_clear = False  # a severity >= 2 error came: only ClearAllErrors (and E-methods) are accepted
        self.ended = False
        self._sock = sock
        self._transcript = transcript
        self._t0 = time.monotonic()
        self._buf = bytearray()
        self._next = {False: 0, True: 0}
        self._stale: set[str] = set()  # tags whose transactions may still answer (aborted, timed out)
        self._errored: set[str] = set()  # tags that ended on '!': a '%' of theirs is tolerated once

    @classmethod
    def open_url(cls, url: str, timeout_s: float = 10.0, connect_timeout_s: float = 5.0) -> IppSession:
        """Connect to `ipp://HOST[:PORT][?log=FILE]`; CMMError naming host:port and the fix."""
        host, port, log = parse_ipp_url(url)
        transcript = None
        if log is not None:
            try:
                transcript = open(log, "x", encoding="ascii")  # noqa: SIM115 (closed by close())
            except FileExistsError:
                raise CMMError(f"{log}: the wire transcript already exists. Fix: name another ?log= file, "
                               "or remove it") from None
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as exc:
            if transcript is not None:
                transcript.close()
            reason = exc.strerror or str(exc) or type(exc).__name__
            raise CMMError(f"cannot reach the I++ server at {host}:{port}: {reason}. Fix: check the host and port "
                           "(I++ servers listen on 1294), that the CMM's I++ server runs, and the network") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return cls(sock, f"{host}:{port}", timeout_s, transcript)

    # --- lines ----------------------------------------------------------------------------------------------

    def _log(self, direction: str, line: bytes) -> None:
        if self._transcript is not None:
            text = line.rstrip(b"\r\n").decode("ascii", "backslashreplace")
            self._transcript.write(f"{time.monotonic() - self._t0:.6f} {direction} {text}\n")
            self._transcript.flush()

    def _fail(self, error: CMMError) -> CMMError:
        self.broken = self.broken or str(error)
        return error

    def _send(self, line: bytes, deadline: float) -> None:
        self._log(">", line)
        try:
            self._sock.settimeout(max(1e-3, deadline - time.monotonic()))
            self._sock.sendall(line)
        except TimeoutError:
            raise self._fail(CMMTimeout(f"the I++ server at {self.where} did not take a command within "
                                        f"{self.timeout_s} s. Fix: check the CMM and the network")) from None
        except OSError as exc:
            raise self._fail(CMMError(f"sending to the I++ server at {self.where} failed: {exc}. Fix: check that "
                                      "the CMM's I++ server still runs")) from exc

    def _read_line(self, deadline: float, waiting_for: str) -> bytes:
        while (nl := self._buf.find(b"\n")) < 0:
            if len(self._buf) > proto.MAX_LINE:
                raise self._fail(CMMProtocolError(f"the I++ server sent {len(self._buf)} bytes without a line "
                                                  f"end while {waiting_for}: {bytes(self._buf[:60])!r}"))
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._fail(CMMTimeout(f"no answer from the I++ server at {self.where} within "
                                            f"{self.timeout_s} s while {waiting_for}. Fix: check the CMM; a "
                                            "slow machine needs a longer timeout"))
            try:
                self._sock.settimeout(remaining)
                chunk = self._sock.recv(4096)
            except TimeoutError:
                continue
            except OSError as exc:
                raise self._fail(CMMError(f"reading from the I++ server at {self.where} failed while "
                                          f"{waiting_for}: {exc}. Fix: check the CMM and the network")) from exc
            if not chunk:
                raise self._fail(CMMError(f"the I++ server at {self.where} closed the connection while "
                                          f"{waiting_for}. Fix: check the CMM's I++ server, then run again"))
            self._buf.extend(chunk)
        line = bytes(self._buf[:nl + 1])
        del self._buf[:nl + 1]
        self._log("<", line)
        return line

    def _next_tag(self, fast: bool) -> str:
        top = 9999 if fast else 99999
        for _ in range(top):
            self._next[fast] = self._next[fast] % top + 1
            tag = f"E{self._next[fast]:04d}" if fast else f"{self._next[fast]:05d}"
            if tag not in self._stale and tag not in self._errored:
                return tag
        raise self._fail(CMMProtocolError("every tag is still in flight"))

    # --- transactions ---------------------------------------------------------------------------------------

    def call(self, command: str, timeout_s: float | None = None) -> list[str]:
        """Run one command to its `%`; the bodies of its `#` lines. CMMServerError on `!`, see the module."""
        if self.broken:
            raise CMMError(f"the I++ session to {self.where} cannot go on: {self.broken}")
        name = command.split("(", 1)[0]
        fast = name in proto.FAST_QUEUE
        tag = self._next_tag(fast)
        line = proto.format_command(tag, command)
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        self._stale.add(tag)  # in flight until its '%' or '!'
        self._send(line, deadline)
        waiting_for = f"waiting for {tag} {name}"
        acked = False
        data: list[str] = []
        while True:
            raw = self._read_line(deadline, waiting_for)
            try:
                response = proto.parse_response(raw)
            except proto.IppLineError as exc:
                raise self._fail(CMMProtocolError(f"the I++ server sent a malformed line while {waiting_for}: "
                                                  f"{exc}")) from None
            if response.tag == proto.EVENT_TAG:
                self._event(response, raw)
            elif response.tag != tag:
                self._other_tag(response, raw, waiting_for)
            elif response.kind == proto.ACK:
                if acked:
                    raise self._fail(CMMProtocolError(f"a second ack {raw!r} while {waiting_for}"))
                acked = True
            elif response.kind == proto.ERROR:
                self._stale.discard(tag)
                self._errored.add(tag)
                error = self._parse_error(response, raw, waiting_for)
                if error.severity >= 2:
                    self.needs_clear = True
                raise CMMServerError(error.severity, error.number, error.method, error.text, command[:120])
            elif not acked:
                raise self._fail(CMMProtocolError(f"{raw!r} came before the ack of {tag} {name}"))
            elif response.kind == proto.DATA:
                data.append(response.body)
            else:  # DONE
                self._stale.discard(tag)
                if name == "ClearAllErrors":
                    self.needs_clear = False
                return data

    def _parse_error(self, response: proto.Response, raw: bytes, waiting_for: str) -> proto.ServerError:
        try:
            return proto.parse_error(response.body, raw.decode("ascii").rstrip())
        except proto.IppLineError as exc:
            raise self._fail(CMMProtocolError(f"a malformed error line while {waiting_for}: {exc}")) from None

    def _event(self, response: proto.Response, raw: bytes) -> None:
        if response.kind == proto.ERROR:
            error = self._parse_error(response, raw, "reading an event")
            self.events.append(error)
            if error.severity >= 2:
                self.needs_clear = True
            logger.warning("I++ server event: %s", error.describe())
        elif response.kind != proto.DATA:
            raise self._fail(CMMProtocolError(f"the server's tag E0000 only carries # and !, got {raw!r}"))

    def _other_tag(self, response: proto.Response, raw: bytes, waiting_for: str) -> None:
        if response.tag in self._errored and response.kind == proto.DONE:
            self._errored.discard(response.tag)  # some servers complete a transaction after its error
            self.tolerated["complete after error"] += 1
        elif response.tag in self._stale:  # an aborted or timed-out transaction finishing late
            self.tolerated["late answer of an aborted transaction"] += 1
            if response.kind in (proto.DONE, proto.ERROR):
                self._stale.discard(response.tag)
        else:
            raise self._fail(CMMProtocolError(f"out of order: {raw!r} while {waiting_for}"))

    # --- ending -----------------------------------------------------------------------------------------------

    def end(self, timeout_s: float = 3.0) -> None:
        """End the session: AbortE if a transaction is open, ClearAllErrors if needed, EndSession; never raises."""
        if self.ended:
            return
        self.ended = True
        if self.broken and not self._stale:
            logger.warning("I++ session to %s not ended with EndSession: %s", self.where, self.broken)
            return
        self.broken = ""  # an interrupted transaction is settled here, with short deadlines
        try:
            if self._stale:
                self.call("AbortE()", timeout_s)
                self.needs_clear = True
            if self.needs_clear:
                self.call("ClearAllErrors()", timeout_s)
            self.call("EndSession()", timeout_s)
        except CMMError as exc:
            logger.warning("I++ session to %s did not end cleanly: %s", self.where, exc)

    def close(self) -> None:
        """End the session and close the connection and the transcript."""
        try:
            self.end()
        finally:
            self._sock.close()
            if self._transcript is not None:
                self._transcript.close()
                self._transcript = None
