"""The simulated CMM's I++ DME server on a loopback TCP port: strict, written from the specification (1.4.3).

One client at a time. Every command is acknowledged (`&`) as it arrives and run in turn by a worker; `#` data
and `%` follow, or one `! Error(...)` that ends the transaction. The fast-queue methods (E-tags: AbortE,
GetErrStatusE) are answered at once. Whatever breaks a rule gets the specification's error and is counted in
`violations` by error number: a line that is not printable ASCII ending in CR LF (0007), an illegal or
reused tag (0001), no space at position 6 (0002), an E-tag on a normal method or the reverse, or a body that
is not `Method(args)` (0008), an unknown method (0501), wrong arguments (0502, 0509, 0510, 1010), a command
before StartSession (0508), anything but ClearAllErrors in the error state that an error of severity >= 2
leaves (0514). A line whose tag cannot be read is answered under E0000.

Faults (`inject`): the next PtMeas answers "surface not found" (1006, severity 2) or "collision" (2504,
severity 3), or the connection is dropped at the next PtMeas.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from drivers.cmm import ipp_protocol as proto
from sim_backend.ipp_machine import BallSource, Machine, ProbeConfig
from sim_backend.ipp_methods import MethodError, ServerStats, Session

logger = logging.getLogger(__name__)
VIOLATIONS = frozenset({"0001", "0002", "0007", "0008", "0501", "0502", "0508", "0509", "0510", "0514", "1010"})
_LINE_ERRORS = {"character": "0007", "tag": "0001", "space": "0002", "kind": "0008", "syntax": "0008"}


@dataclass
class IppFaults:
    """Faults for the next PtMeas commands (counts)."""

    surface_not_found: int = 0
    collision: int = 0
    drop: int = 0


class IppServer:
    """The I++ server of the simulated CMM; `url` is what a client connects to."""

    def __init__(self, balls: BallSource, config: ProbeConfig | None = None, seed: int = 0,
                 host: str = "127.0.0.1", port: int = 0) -> None:
        self.config = config or ProbeConfig()
        self.machine = Machine(balls, self.config, np.random.default_rng(seed))
        self.faults = IppFaults()
        self.violations: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()  # every error sent, by number
        self.received: deque[str] = deque(maxlen=20000)
        self.stats = ServerStats()
        self.connections = 0
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.1)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._conn: socket.socket | None = None

    @property
    def url(self) -> str:
        """ipp://HOST:PORT of the listening socket."""
        host, port = self._listener.getsockname()[:2]
        return f"ipp://{host}:{port}"

    def start(self) -> IppServer:
        """Serve in a thread until stop()."""
        self._thread = threading.Thread(target=self._serve, name="sim-ipp", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the sockets (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._listener.close()

    def __enter__(self) -> IppServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject(self, **faults: int) -> None:
        """Arm faults for the next PtMeas commands, e.g. inject(surface_not_found=1); see IppFaults."""
        with self._lock:
            for key, value in faults.items():
                if not hasattr(self.faults, key):
                    raise ValueError(f"unknown I++ fault {key!r}; choose from {list(vars(self.faults))}")
                setattr(self.faults, key, int(value))

    # --- the connection ----------------------------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with conn:
                _Connection(self, conn).run()

    def _count(self, number: str) -> None:
        self.errors[number] += 1
        if number in VIOLATIONS:
            self.violations[number] += 1

    def _take_fault(self) -> str:
        with self._lock:
            for key, number in (("drop", "drop"), ("collision", "2504"), ("surface_not_found", "1006")):
                if getattr(self.faults, key) > 0:
                    setattr(self.faults, key, getattr(self.faults, key) - 1)
                    return number
        return ""


class _Connection:
    """One client's session: the reader (this thread, fast queue) and the worker (normal queue)."""

    def __init__(self, server: IppServer, conn: socket.socket) -> None:
        self.server = server
        self.conn = conn
        self.in_flight: set[str] = set()
        self.queue: queue.Queue[proto.Command | None] = queue.Queue()
        self.abort = threading.Event()
        self.executing = ""  # the tag the worker runs now
        self.closed = threading.Event()
        self.send_lock = threading.Lock()
        self.state = Session(server.machine, server.config, server.stats, server._take_fault, self.abort)

    def run(self) -> None:
        worker = threading.Thread(target=self._work, name="sim-ipp-worker", daemon=True)
        worker.start()
        self.conn.settimeout(0.1)
        buf = bytearray()
        try:
            while not self.server._stop.is_set() and not self.closed.is_set():
                try:
                    chunk = self.conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not chunk:
                    break
                buf.extend(chunk)
                while (nl := buf.find(b"\n")) >= 0:
                    line = bytes(buf[:nl + 1])
                    del buf[:nl + 1]
                    self._line(line)
                if len(buf) > proto.MAX_LINE:
                    buf.clear()
                    self._error(proto.EVENT_TAG, "0008", "")
        finally:
            self.closed.set()
            self.queue.put(None)
            worker.join(timeout=5.0)

    def _send(self, data: bytes) -> None:
        with self.send_lock:
            if self.closed.is_set():
                return
            try:
                self.conn.sendall(data)
            except OSError:
                self.closed.set()

    def _error(self, tag: str, number: str, method: str) -> None:
        self.server._count(number)
        error = proto.standard_error(number, method)
        if error.severity >= 2:
            self.state.error_state = True
        self.in_flight.discard(tag)
        self._send(proto.format_response(tag, proto.ERROR, proto.format_error(error)))

    def _line(self, line: bytes) -> None:
        self.server.received.append(line.decode("ascii", "backslashreplace").rstrip("\r\n"))
        try:
            command = proto.parse_command(line)
        except proto.IppLineError as exc:
            text = line.decode("ascii", "replace")
            tag = text[:5] if exc.reason != "tag" and len(text) >= 5 else proto.EVENT_TAG
            try:
                proto.format_response(tag, proto.ACK)
            except proto.IppLineError:
                tag = proto.EVENT_TAG
            self._error(tag, _LINE_ERRORS[exc.reason], "")
            return
        tag, name = command.tag, command.name
        if tag == proto.EVENT_TAG or tag in self.in_flight:
            self._error(proto.EVENT_TAG if tag == proto.EVENT_TAG else tag, "0001", name)
            return
        if tag.startswith("E") != (name in proto.FAST_QUEUE):
            self._error(tag, "0008", name)
            return
        self.in_flight.add(tag)
        self._send(proto.format_response(tag, proto.ACK))
        if name in proto.FAST_QUEUE:
            self._fast(command)
        else:
            self.queue.put(command)

    def _fast(self, command: proto.Command) -> None:
        if command.args:
            self._error(command.tag, "0502", command.name)
            return
        if command.name == "GetErrStatusE":
            self._send(proto.format_response(command.tag, proto.DATA, f"ErrStatus({int(self.state.error_state)})"))
        elif command.name == "AbortE":
            if self.executing:
                self.abort.set()
            while True:
                try:
                    queued = self.queue.get_nowait()
                except queue.Empty:
                    break
                if queued is not None:
                    self._error(queued.tag, "0006", queued.name)
        else:
            self._error(command.tag, "0501", command.name)
            return
        self.in_flight.discard(command.tag)
        self._send(proto.format_response(command.tag, proto.DONE))

    def _work(self) -> None:
        while True:
            command = self.queue.get()
            if command is None or self.closed.is_set():
                return
            self.server.stats.methods[command.name] += 1
            self.executing = command.tag
            try:
                bodies = self.state.execute(command)
            except MethodError as fail:
                if fail.number == "drop":
                    self.closed.set()
                    with contextlib.suppress(OSError):
                        self.conn.shutdown(socket.SHUT_RDWR)
                    return
                self._error(command.tag, fail.number, command.name)
                continue
            finally:
                self.executing = ""
            if self.abort.is_set():
                self.abort.clear()
                self._error(command.tag, "0006", command.name)
                continue
            for body in bodies:
                self._send(proto.format_response(command.tag, proto.DATA, body))
            self.in_flight.discard(command.tag)
            self._send(proto.format_response(command.tag, proto.DONE))
