"""Seeing the rig while it runs: the scene at 30 Hz into the log, and a live Foxglove WebSocket view.

- `LogFanout` stands where the controller and the campaign expect a log: it hands every message to the MCAP
  writer, offers it to the live view, and remembers the last CMM balls for the scene. It only queues.
- `ScenePublisher` is a thread that samples the controller and the drives at `rate_hz` (never the control
  thread) and logs a `foxglove.SceneUpdate` on /scene plus the commanded frame on /tf.
- `LiveView` serves the same topics with foxglove-sdk's WebSocket server (subprotocol foxglove.websocket.v1).
  Its own thread publishes from a bounded queue: a slow or vanished client, or a full queue, costs the loop
  nothing (the message is dropped and counted). It binds to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from hil import logformat as fmt
from hil.scene import RigSnapshot, scene_update
from kinematics import Geometry

logger = logging.getLogger(__name__)
SCENE_RATE_HZ = 30.0
LIVE_RATE_HZ = 30.0  # the most a high-rate topic is sent to viewers; events, samples and states always go
ALWAYS_LIVE = {fmt.TOPIC_EVENTS, fmt.TOPIC_SAMPLES, fmt.TOPIC_STATE, fmt.TOPIC_CMM_BALLS, fmt.TOPIC_CMM_POSE}


class LiveViewError(Exception):
    """The live view cannot start; says what to do."""


class LiveView:
    """The log's topics over the Foxglove WebSocket protocol, published off the control thread."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, queue_size: int = 4096) -> None:
        try:
            import foxglove
        except ImportError as error:
            raise LiveViewError(f"the live view needs foxglove-sdk ({error}). Fix: pip install foxglove-sdk") from None
        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="stewart-hil", host=host, port=port, context=self._context)
        except Exception as error:  # the SDK raises its own RuntimeError subclasses
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: {error}. Fix: choose another "
                                "--live port, or stop what holds it") from None
        self.host, self.port = host, int(self._server.port)
        self._queue: queue.Queue[tuple[str, Mapping[str, Any], int] | None] = queue.Queue(queue_size)
        self._channels: dict[str, Any] = {}
        self._last_sent: dict[str, int] = {}
        self.dropped = 0
        self.sent = 0
        self._thread = threading.Thread(target=self._run, name="stewart-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """ws://host:port of the server."""
        return f"ws://{self.host}:{self.port}"

    def offer(self, topic: str, payload: Mapping[str, Any], log_time_ns: int) -> None:
        """Queue a message for viewers; never blocks. High-rate topics are thinned to LIVE_RATE_HZ."""
        if topic not in ALWAYS_LIVE:
            last = self._last_sent.get(topic, 0)
            if log_time_ns - last < 1e9 / LIVE_RATE_HZ:
                return
            self._last_sent[topic] = log_time_ns
        try:
            self._queue.put_nowait((topic, payload, log_time_ns))
        except queue.Full:
            self.dropped += 1

    def _channel(self, topic: str) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            name = fmt.TOPIC_SCHEMAS.get(topic, "")
            schema = self._foxglove.Schema(name=name, encoding="jsonschema",
                                           data=json.dumps(fmt.SCHEMAS[name]).encode()) if name else None
            channel = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
            self._channels[topic] = channel
        return channel

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            topic, payload, log_time_ns = item
            try:
                self._channel(topic).log(dict(payload), log_time=log_time_ns)
                self.sent += 1
            except Exception:  # a viewer problem must never end the campaign
                logger.exception("live view: publishing on %s failed", topic)

    def close(self) -> None:
        """Stop publishing and the server (idempotent)."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(5.0)
        with contextlib.suppress(Exception):
            self._server.stop()


@contextlib.contextmanager
def open_live_view(host: str, port: int | None) -> Iterator[LiveView | None]:
    """A LiveView on host:port for the duration (None when `port` is None); prints where to connect."""
    if port is None:
        yield None
        return
    live = LiveView(host, port)
    print(f"live view: {live.url} (Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr, flush=True)
    try:
        yield live
    finally:
        live.close()


class LogFanout:
    """A log for the controller and the campaign: writer first, then the live view; keeps the last CMM balls."""

    def __init__(self, writer: Any, live: LiveView | None = None) -> None:
        self.writer = writer
        self.live = live
        self.balls_base_mm: np.ndarray | None = None
        self.sample_readings_mm: np.ndarray | None = None

    def log(self, topic: str, payload: Mapping[str, Any], log_time_ns: int | None = None,
            wait_s: float = 0.0) -> bool:
        """Queue one message (log time default: now, ns), waiting at most `wait_s` for the writer's room."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        accepted: bool = self.writer.log(topic, payload, t, wait_s)
        if topic == fmt.TOPIC_SAMPLES and payload.get("balls_base_mm"):
            self.balls_base_mm = np.asarray(payload["balls_base_mm"], dtype=np.float64)
            self.sample_readings_mm = np.asarray(payload["readings_mm"], dtype=np.float64)
        if self.live is not None:
            self.live.offer(topic, payload, t)
        return accepted

    @property
    def error(self) -> BaseException | None:
        """Why the writer stopped, if it did."""
        error: BaseException | None = self.writer.error
        return error

    def event(self, message: str, level: int = fmt.LOG_INFO, time_ns: int | None = None) -> bool:
        """An event on /events."""
        t = time.time_ns() if time_ns is None else time_ns
        return self.log(fmt.TOPIC_EVENTS, fmt.log_event(message, t, level), t)

    def __getattr__(self, name: str) -> Any:  # metadata(), pending(), finish(): the writer's own
        return getattr(self.writer, name)


class ScenePublisher:
    """A thread that logs the rig's scene and the commanded frame at `rate_hz`, from the controller's state."""

    def __init__(self, log: LogFanout, geometry: Geometry, controller: Any, drive_states: Callable[[], list[Any]],
                 rate_hz: float = SCENE_RATE_HZ) -> None:
        self.log, self.geometry, self.controller = log, geometry, controller
        self.drive_states = drive_states
        self.period_s = 1.0 / rate_hz
        self.published = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stewart-scene", daemon=True)

    def __enter__(self) -> ScenePublisher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def snapshot(self) -> RigSnapshot:
        """What the scene shows now."""
        states = [getattr(s, "name", None) for s in self.drive_states()]
        commanded = self.controller.commanded_pose
        return RigSnapshot(time.time_ns(), self.controller.measured_pose,
                           None if commanded is None else np.asarray(commanded), states, self.log.balls_base_mm,
                           self.log.sample_readings_mm)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period_s
            try:
                snap = self.snapshot()
                self.log.log(fmt.TOPIC_SCENE, scene_update(self.geometry, snap), snap.time_ns)
                if snap.commanded is not None:
                    self.log.log(fmt.TOPIC_TF, fmt.frame_transform(snap.commanded, snap.time_ns,
                                                                   fmt.COMMANDED_FRAME), snap.time_ns)
                self.published += 1
            except Exception:  # the picture must never stop the platform
                logger.exception("scene publisher: a snapshot failed")
