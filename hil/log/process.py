"""The MCAP writer in a process of its own, so that logging costs the control process almost nothing.

In one process, the writer thread's JSON encoding and MCAP records (about 190 µs of interpreter time per
500 Hz cycle) compete with the control loop for the interpreter lock. Here the control process keeps only
the queue (`QueuedLog`: `log()` appends, never blocks) and a sender thread that pickles everything queued
every 10 ms, in pieces of a cycle's messages, into one pipe write (about 15 µs per cycle), woken by the loop
as it ends a cycle, so that the pickling falls in the loop's idle time;
`python -m hil.log` (hil/log/__main__.py) unpickles it into a `LogWriter` (JSON, zstd, fsync every `flush_interval_s`).

The log survives its writer's parent: when the control process dies, even by SIGKILL, the writer process reads the
end of its pipe and closes the file with its footer. It ignores SIGINT (the operator's Ctrl-C is the controller's to
handle), and SIGTERM while its parent lives (a SIGTERM to the group stops the controller, which still logs why, then
ends the log); with the parent gone, SIGTERM finishes the file. It runs at nice 19: on a busy machine the scheduler
must not keep a thread of the control process (one holding the interpreter lock that the loop waits for) behind it.
Drops are counted on both sides and logged.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Mapping
from types import FrameType
from typing import IO, Any

from hil.log.writer import _STOP, METADATA, LogWriter, QueuedLog
from hil.realtime import drop_realtime_for_this_thread

logger = logging.getLogger(__name__)

START_TIMEOUT_S = 30.0  # a spawned interpreter imports mcap and numpy first
BACKGROUND_NICE = 19  # the writer process's nice value (its threads inherit it)
PICKLE_ITEMS = 8  # messages per pickle: about one 500 Hz cycle's


class LogProcessError(RuntimeError):
    """The writer process did not start, or ended before the log was finished."""


class ProcessLogWriter(QueuedLog):
    """LogWriter's interface, with the writing in a process of its own; for logs that go to a file.

    `written` counts the messages handed to the writer process, and after `finish()` those it wrote;
    `dropped` adds the ones it could not write (e.g. not JSON-encodable) to the ones this side dropped.
    `time_scale` stretches the wait for its interpreter to start (`stewart run --time-scale`).
    """

    def __init__(self, output: str | os.PathLike[str], *, queue_size: int = 200_000, flush_interval_s: float = 0.5,
                 chunk_size: int = 256 * 1024, metadata: Mapping[str, Mapping[str, str]] | None = None,
                 drain_interval_s: float = 0.01, time_scale: float = 1.0) -> None:
        super().__init__(queue_size, drain_interval_s)
        # its own interpreter, not a fork of a process with threads and an open bus, nor a re-run of __main__
        self._process = _start_at_normal_priority([sys.executable, "-m", "hil.log"])  # hil/log/__main__.py
        assert self._process.stdin is not None and self._process.stdout is not None
        self._pipe, self._replies = self._process.stdin, self._process.stdout
        options = {"path": os.path.abspath(output), "flush_interval_s": flush_interval_s, "chunk_size": chunk_size,
                   "metadata": {name: dict(record) for name, record in (metadata or {}).items()}}
        with contextlib.suppress(OSError):  # if it did not start, the reply says so
            self._write_frame(pickle.dumps(options, protocol=pickle.HIGHEST_PROTOCOL))
        reply = self._reply(START_TIMEOUT_S * time_scale, "start")  # a start-up wait: scaled like the others
        if reply["kind"] == "error":
            self._process.wait(5.0)
            raise OSError(reply["message"])
        self._start_drain("stewart-log-sender")

    @property
    def writer_pid(self) -> int:
        """The process id of the writer process."""
        return self._process.pid

    def _write_frame(self, data: bytes) -> None:
        self._pipe.write(_framed(data))
        self._pipe.flush()

    def _reply(self, timeout_s: float | None, what: str) -> dict[str, Any]:
        if timeout_s is None or select.select([self._replies], [], [], timeout_s)[0]:
            line = self._replies.readline()
            if line:
                reply: dict[str, Any] = json.loads(line)
                return reply
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait()
        raise LogProcessError(f"the log writer process did not {what} (exit code {self._process.returncode}); "
                              "its error, if it printed one, is above")

    def finish(self) -> None:
        """Hand over everything queued; the writer process writes it, the summary and the footer, and ends."""
        if not self._stop_drain():
            return
        with contextlib.suppress(OSError):
            self._pipe.close()  # the writer process reads to the end, finishes the file and reports
        try:
            report = self._reply(None, "finish the log")
        except LogProcessError as exc:
            self.error = self.error or exc
            logger.error("%s", exc)
        else:
            self.written = int(report["written"])
            self.dropped += int(report["dropped"])
            if report["error"]:
                self.error = LogProcessError(report["error"])
        finally:
            self._process.wait()
            self._replies.close()

    def _send(self, batch: list[Any]) -> None:
        """Hand `batch` over in one write, pickled in pieces of `PICKLE_ITEMS` messages: one `pickle.dumps`
        holds the interpreter lock throughout (~85 µs for a 10 ms batch at 500 Hz), a piece ~20 µs, so the
        loop thread never waits longer than that for the lock when it wakes."""
        frames, dropped = [], self.dropped
        for start in range(0, len(batch), PICKLE_ITEMS):
            frames.append(self._frame(batch[start:start + PICKLE_ITEMS]))
        self._pipe.write(b"".join(frames))
        self._pipe.flush()
        self.written += len(batch) - (self.dropped - dropped)

    def _frame(self, items: list[Any]) -> bytes:
        """One length-prefixed pickle of `items`; a payload that cannot be pickled costs that message only."""
        try:
            data = pickle.dumps(items, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:
            kept = []
            for item in items:
                try:
                    pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception:
                    self.dropped += 1
                    logger.exception("message on %s could not be handed to the log writer; dropped", item[0])
                else:
                    kept.append(item)
            data = pickle.dumps(kept, protocol=pickle.HIGHEST_PROTOCOL)
        return _framed(data)

    def _run(self) -> None:
        drop_realtime_for_this_thread()
        queue = self._queue
        try:
            while True:
                self._wake.wait(self._drain_wait_s())
                self._wake.clear()
                batch, stop = [], False
                while queue:
                    item = queue.popleft()
                    if item is _STOP:
                        stop = True
                        break
                    batch.append(item)
                drops = self._drops_event(force=stop)
                if drops is not None:
                    batch.append(drops)
                if batch:
                    self._send(batch)
                if stop:
                    return
        except BaseException as error:  # the writer process is gone: keep why, log() then returns False
            self.error = error
            logger.exception("the log writer process cannot be reached; further messages are dropped")


def _start_at_normal_priority(args: list[str]) -> subprocess.Popen[bytes]:
    """Popen from a thread on normal scheduling: a child inherits the policy of the thread that forks it, so
    neither its start-up nor the threads its imports make (OpenBLAS workers) run at real-time priority."""
    started: list[subprocess.Popen[bytes] | BaseException] = []

    def start() -> None:
        drop_realtime_for_this_thread()
        try:
            # from the folder that holds this checkout's `hil`, so that `-m hil.log` runs this code
            root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            started.append(subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=root))
        except BaseException as exc:  # raised again on the caller's thread
            started.append(exc)

    thread = threading.Thread(target=start, name="stewart-log-spawn")
    thread.start()
    thread.join()
    if isinstance(started[0], BaseException):
        raise started[0]
    return started[0]


class _Terminated(Exception):
    """SIGTERM in the writer process once its parent is gone: finish the file, then end."""


def _on_sigterm(parent_pid: int, signum: int, frame: FrameType | None) -> None:
    if os.getppid() == parent_pid:
        # A SIGTERM to the whole group (`timeout`, a process manager): the control process stops and still
        # logs why; it closes the pipe when done (or dies, which closes it too), and the file ends then.
        return
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the footer is being written
    raise _Terminated


def _framed(data: bytes) -> bytes:
    """`data` as one pipe message: its length (4 bytes, little-endian), then the bytes."""
    return struct.pack("<I", len(data)) + data


def _read_frame(stream: IO[bytes]) -> bytes | None:
    """One length-prefixed frame, or None at the end of the pipe."""
    header = stream.read(4)
    if len(header) < 4:
        return None
    (size,) = struct.unpack("<I", header)
    data = stream.read(size)
    return data if len(data) == size else None


def _reply_line(stream: IO[bytes], **reply: Any) -> None:
    with contextlib.suppress(OSError):  # nobody listens any more: the parent died
        stream.write(json.dumps(reply).encode() + b"\n")
        stream.flush()


def main() -> int:
    """The writer process: frames from stdin into a LogWriter until stdin ends, then a report on stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, functools.partial(_on_sigterm, os.getppid()))
    drop_realtime_for_this_thread()
    with contextlib.suppress(OSError):  # background work: never ahead of the control process's normal threads,
        os.nice(BACKGROUND_NICE - os.nice(0))  # e.g. the sender, which may hold the interpreter lock the loop wants
    messages, replies = sys.stdin.buffer, sys.stdout.buffer
    first = _read_frame(messages)
    if first is None:
        return 2
    options = pickle.loads(first)
    try:
        writer = LogWriter(options["path"], flush_interval_s=options["flush_interval_s"],
                           chunk_size=options["chunk_size"], metadata=options["metadata"])
    except OSError as exc:
        _reply_line(replies, kind="error", message=f"cannot write the log {options['path']}: {exc}")
        return 1
    _reply_line(replies, kind="ready")
    try:
        with writer:
            while (frame := _read_frame(messages)) is not None:  # None: finish(), or the parent died
                for topic, log_time_ns, payload in pickle.loads(frame):
                    if topic == METADATA:
                        writer.metadata(*payload)
                    else:
                        writer.log(topic, payload, log_time_ns, wait_s=60.0)
    except _Terminated:
        pass
    error = writer.error
    _reply_line(replies, kind="done", written=writer.written, dropped=writer.dropped,
                error=f"{type(error).__name__}: {error}" if error is not None else "")
    return 0

