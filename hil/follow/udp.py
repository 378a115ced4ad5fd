"""The UDP side of following: a receiver thread that keeps the newest sample, and the feedback sender.

The receiver decodes each datagram on its own thread, counts what is bad (size, magic, a value not finite),
what is late (a sequence not after the newest: out of order or repeated; but after `restart_s` without a newer
one, a lower sequence is a sender that started again, and is followed) and what is outside the workspace or
the stroke (every such sample, with `check`), and keeps only the newest sample, converted to mm and rad, as one
reference that the cycle reads without a lock (hil.loop.streaming); a refused one is marked so.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.follow.datagrams import DatagramError, decode_sample, encode_feedback, is_newer
from hil.log import format as fmt
from hil.loop import StreamSample
from kinematics import Pose, pose_from_display, pose_to_display

logger = logging.getLogger(__name__)
LOGGED_BAD = 20  # bad datagrams logged one by one; after that counted only
RECEIVE_BUFFER = 1 << 20
RESTART_S = 1.0  # a sequence that is not newer, after this long without a newer one: the sender started again


class FollowError(Exception):
    """A follow input cannot be used (an address, a port, a trajectory file); says what to do."""


def parse_address(text: str, what: str) -> tuple[str, int]:
    """HOST:PORT as (host, port); FollowError with the fix otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise FollowError(f"{what} {text!r} is not HOST:PORT. Fix: give e.g. 127.0.0.1:25000")
    return host.strip("[]"), int(port)


def bind_udp(host: str, port: int, what: str) -> socket.socket:
    """A UDP socket bound to host:port; FollowError saying what to do when the port is in use."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        sock.bind((host, port))
    except OSError as error:
        sock.close()
        if error.errno == errno.EADDRINUSE:
            raise FollowError(f"{what} {host}:{port} is in use by another program. Fix: stop it, or give another "
                              "port (the sender must then send there)") from None
        raise FollowError(f"cannot bind {what} {host}:{port}: {error.strerror}. Fix: give an address of this "
                          "machine (127.0.0.1 for this machine only, 0.0.0.0 to serve other hosts)") from None
    return sock


@dataclass
class StreamCounts:
    """What the receiver saw: datagrams received, bad ones, late (out of order or repeated) ones, refused ones."""

    received: int = 0
    bad: int = 0
    late: int = 0
    outside: int = 0  # good samples outside the workspace or the stroke (with a check)
    restarts: int = 0  # times the sender's sequence started again (a lower one after `restart_s` without a newer)


class UdpStream:
    """Receives samples on `sock` in a thread; `newest()` is the newest good sample (a SampleSource)."""

    def __init__(self, sock: socket.socket, log: Any = None, check: Callable[[Pose], str] | None = None,
                 restart_s: float = RESTART_S) -> None:
        self.sock, self.log, self.check = sock, log, check
        self.restart_ns = round(restart_s * 1e9)
        self._accepted_ns = 0  # arrival of the newest sample taken
        self.counts = StreamCounts()
        self._newest: StreamSample | None = None
        self._last_sequence: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stewart-follow-udp", daemon=True)

    @property
    def address(self) -> tuple[str, int]:
        """Where it listens (host, port)."""
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def newest(self) -> StreamSample | None:
        """The newest good sample so far, or None."""
        return self._newest

    def __enter__(self) -> UdpStream:
        self.sock.settimeout(0.1)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def handle(self, data: bytes, arrival_ns: int) -> None:
        """One datagram (the receive thread; a test may call it directly)."""
        counts = self.counts
        counts.received += 1
        try:
            sample = decode_sample(data)
        except DatagramError as error:
            counts.bad += 1
            self._event(f"bad datagram {counts.bad} refused: {error}", counts.bad)
            return
        if not is_newer(sample.sequence, self._last_sequence):
            if arrival_ns - self._accepted_ns <= self.restart_ns:
                counts.late += 1
                return
            counts.restarts += 1  # nothing newer for so long: the sender started again from a lower sequence
            self._event(f"the sender's sequence started again at {sample.sequence} (it was at "
                        f"{self._last_sequence}); following it", counts.restarts)
        self._last_sequence, self._accepted_ns = sample.sequence, arrival_ns
        pose: Pose = pose_from_display(np.array(sample.pose_mm_deg, dtype=np.float64))
        refused = self.check(pose) if self.check is not None else ""
        if refused:
            counts.outside += 1
            self._event(f"sample {sample.sequence} refused, held at the last reachable pose: {refused}",
                        counts.outside)
        self._newest = StreamSample(sample.sequence, sample.sender_time_s, pose, arrival_ns, self.check is not None,
                                    refused)

    def _event(self, text: str, count: int) -> None:
        if self.log is None or count > LOGGED_BAD:
            return
        if count == LOGGED_BAD:
            text += "; further bad datagrams are counted, not logged"
        self.log.event(text, fmt.LOG_WARNING)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                if not self._stop.is_set():
                    logger.exception("the follow receiver stopped")
                return
            self.handle(data, time.monotonic_ns())


class FeedbackSender:
    """Sends one feedback datagram per cycle to `address` from the cycle's thread; never blocks, never raises."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET6 if ":" in address[0] else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.failed = 0

    def __call__(self, cycle: int, now_ns: int, measured: Pose | None, state: int, sequence: int) -> None:
        """One feedback (hil.loop.streaming.Feedback)."""
        shown = [math.nan] * 6 if measured is None else pose_to_display(measured).tolist()
        try:
            self.sock.sendto(encode_feedback(cycle, now_ns / 1e9, shown, state, sequence), self.address)
            self.sent += 1
        except OSError:  # nobody listening (ICMP refused), a full buffer: the next cycle sends again
            self.failed += 1

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
