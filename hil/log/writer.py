"""The MCAP writer: a bounded buffer drained by one writer thread, so logging never blocks the control loop.

Like mcap's protobuf writer: a topic -> channel cache, `time.time_ns()` log times by default, a context manager
and an idempotent `finish()`. Chunks are closed and the file fsynced at least every `flush_interval_s`
(default 0.5 s), so a killed process loses at most about that much. When the buffer is full, messages are
dropped and counted, and the count is logged as an event once the writer catches up: never silently.

`log()` appends to a deque (atomic, no lock, no wake-up) and the writer drains it every `drain_interval_s`
(10 ms): a `queue.Queue` woke the writer thread for every message, ~4000 hand-overs of the interpreter lock
a second between it and the control loop at 500 Hz. While a control loop runs, it wakes the drain as it ends
a cycle (`cycle_ended`), so the drain does not take the lock at the moment the loop wakes for its deadline.
The queue front is `QueuedLog`; `stewart run` writes through hil.log.process.ProcessLogWriter, which runs this
writer in a process of its own.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import IO, Any, Self

from mcap.writer import CompressionType, Writer

from hil.log import format as fmt
from hil.realtime import drop_realtime_for_this_thread

logger = logging.getLogger(__name__)
_STOP = object()
METADATA = "__metadata__"  # the topic of a queued metadata record
PACED_FALLBACK = 5  # a drain paced by the loop's cycles waits at most this many drain intervals for the next


class QueuedLog:
    """The front of a log writer, on the caller's thread: `log()` appends to a bounded deque and never blocks;
    a subclass drains it (LogWriter: into an MCAP file on a thread; hil.log.process: to a writer process)."""

    def __init__(self, queue_size: int, drain_interval_s: float) -> None:
        self._queue: deque[Any] = deque()
        self._queue_size = queue_size
        self._wake = threading.Event()  # set by finish(), a waiting log() and cycle_ended(): drain now
        self._drain_interval_s = drain_interval_s
        self._drain_interval_ns = round(drain_interval_s * 1e9)
        self._next_drain_ns = 0  # the next cycle end that wakes the drain (cycle_ended)
        self._lock = threading.Lock()
        self._finished = False
        self.dropped = 0
        self._dropped_reported = 0
        self.written = 0
        self.error: BaseException | None = None

    def log(self, topic: str, payload: Mapping[str, Any] | bytes, log_time_ns: int | None = None,
            wait_s: float = 0.0) -> bool:
        """Queue one message, waiting at most `wait_s` for room (0: never blocks); False, counted, if it fails."""
        if self._finished or self.error is not None:
            self.dropped += 1
            return False
        item = (topic, time.time_ns() if log_time_ns is None else log_time_ns, payload)
        if len(self._queue) >= self._queue_size and not self._wait_for_room(wait_s):
            self.dropped += 1
            return False
        self._queue.append(item)
        return True

    def cycle_ended(self) -> None:
        """The control loop ends a cycle and sleeps till its next deadline: drain now if an interval has passed,
        so that the drain runs in the loop's idle time, not at a random moment such as the loop's next wake-up
        (the pickling holds the interpreter lock that the waking loop needs)."""
        now_ns, interval_ns = time.monotonic_ns(), self._drain_interval_ns
        if now_ns >= self._next_drain_ns:
            on_grid = now_ns - self._next_drain_ns < interval_ns  # steps of an interval, not of when cycles end
            self._next_drain_ns = (self._next_drain_ns if on_grid else now_ns) + interval_ns
            self._wake.set()

    def _drain_wait_s(self) -> float:
        """The drain's sleep: a drain interval, or, while the loop's cycles pace it (one woke it within the last
        `PACED_FALLBACK` intervals), that many intervals."""
        paced = time.monotonic_ns() < self._next_drain_ns + (PACED_FALLBACK - 1) * self._drain_interval_ns
        return self._drain_interval_s * (PACED_FALLBACK if paced else 1)

    def _wait_for_room(self, wait_s: float) -> bool:
        """Wait at most `wait_s` for the writer to make room (never for the control loop: it passes 0)."""
        deadline = time.monotonic() + wait_s
        while len(self._queue) >= self._queue_size:
            if time.monotonic() >= deadline or self.error is not None:
                return False
            self._wake.set()
            time.sleep(0.001)
        return True

    def event(self, message: str, level: int = fmt.LOG_INFO, time_ns: int | None = None) -> bool:
        """Queue a foxglove.Log event."""
        now = time.time_ns() if time_ns is None else time_ns
        return self.log(fmt.TOPIC_EVENTS, fmt.log_event(message, now, level), now)

    def metadata(self, name: str, record: Mapping[str, object]) -> None:
        """Queue a metadata record; values are written as strings."""
        self._queue.append((METADATA, 0, (name, {str(k): str(v) for k, v in record.items()})))

    @property
    def pending(self) -> int:
        """Messages queued but not yet written."""
        return len(self._queue)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def finish(self) -> None:
        """Write or hand over everything queued and end the log; safe to call twice."""
        raise NotImplementedError

    def _start_drain(self, name: str) -> None:
        """Start the thread that drains the queue (`_run`)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        raise NotImplementedError

    def _stop_drain(self) -> bool:
        """For the first caller of finish(): the drain empties the queue and ends; False for any later one."""
        with self._lock:
            if self._finished:
                return False
            self._finished = True
        if self._thread.is_alive():
            self._queue.append(_STOP)
            self._wake.set()
        self._thread.join()
        return True

    def _drops_event(self, force: bool = False) -> tuple[str, int, dict[str, Any]] | None:
        """The event that reports messages dropped since the last report (once the queue has room again)."""
        dropped = self.dropped
        if dropped > self._dropped_reported and (force or len(self._queue) < self._queue_size // 2):
            now = time.time_ns()
            text = (f"log writer dropped {dropped - self._dropped_reported} messages: a full queue, or payloads it "
                    f"could not encode ({dropped} in all)")
            logger.warning(text)
            self._dropped_reported = dropped
            return fmt.TOPIC_EVENTS, now, fmt.log_event(text, now, fmt.LOG_WARNING)
        return None


class LogWriter(QueuedLog):
    """Writes JSON messages to an MCAP file or stream off the caller's thread."""

    def __init__(self, output: str | os.PathLike[str] | IO[bytes], *, queue_size: int = 200_000,
                 flush_interval_s: float = 0.5, chunk_size: int = 256 * 1024,
                 metadata: Mapping[str, Mapping[str, str]] | None = None, drain_interval_s: float = 0.01) -> None:
        super().__init__(queue_size, drain_interval_s)
        self._owns_stream = isinstance(output, str | os.PathLike)
        self._stream: IO[bytes] = open(output, "wb") if isinstance(output, str | os.PathLike) else output  # noqa: SIM115
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=fmt.PROFILE, library=f"stewart-hil/{software_version()}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._flush_interval_s = flush_interval_s
        for name, record in (metadata or {}).items():
            self._writer.add_metadata(name, dict(record))
        self._stream.flush()  # a valid (header-only) MCAP file from the start
        self._start_drain("stewart-log-writer")

    def finish(self) -> None:
        """Write everything queued, the summary and the footer, and close the file; safe to call twice."""
        if not self._stop_drain():
            return
        try:
            self._report_drops(force=True)
            self._writer.finish()
            self._stream.flush()
            if self._owns_stream:
                os.fsync(self._stream.fileno())
        finally:
            if self._owns_stream:
                self._stream.close()

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema_name = fmt.TOPIC_SCHEMAS.get(topic, "")
            schema_id = self._schemas.get(schema_name, 0)
            if schema_name and not schema_id:
                schema_id = self._writer.register_schema(schema_name, "jsonschema",
                                                         fmt.encode(fmt.SCHEMAS[schema_name]))
                self._schemas[schema_name] = schema_id
            channel = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel
        return channel

    def _write(self, item: Any) -> None:
        topic, log_time, payload = item
        if topic == METADATA:
            self._writer.add_metadata(*payload)
            return
        try:
            data = fmt.encode(payload)
        except (TypeError, ValueError):  # one bad payload costs that message, never the writer
            self.dropped += 1
            logger.exception("message on %s could not be encoded; dropped", topic)
            return
        self._writer.add_message(self._channel(topic), log_time, data, log_time)
        self.written += 1

    def _report_drops(self, force: bool = False) -> None:
        item = self._drops_event(force)
        if item is not None:
            self._write(item)

    def _run(self) -> None:
        drop_realtime_for_this_thread()  # bulk JSON and compression must never hold a core at RT priority
        next_flush = time.monotonic() + self._flush_interval_s
        queue = self._queue
        try:
            while True:
                while queue:  # everything queued so far, then a pause: one wake-up per drain, not per message
                    item = queue.popleft()
                    if item is _STOP:
                        return
                    self._write(item)
                    if time.monotonic() >= next_flush:
                        break
                if time.monotonic() < next_flush and not queue:
                    self._wake.wait(min(self._drain_wait_s(), max(0.0, next_flush - time.monotonic())))
                    self._wake.clear()
                if time.monotonic() >= next_flush:
                    self._report_drops()
                    self._writer.flush()
                    if self._owns_stream:
                        os.fsync(self._stream.fileno())
                    next_flush = time.monotonic() + self._flush_interval_s
        except BaseException as error:  # keep the error for the owner (log() then returns False); never silent
            self.error = error
            logger.exception("MCAP log writer failed; further messages are dropped")


def software_version() -> str:
    """The installed stewart-hil version (0+unknown when run from a bare checkout)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("stewart-hil")
    except PackageNotFoundError:
        return "0+unknown"
