"""Seeing the rig while it runs: the scene at 30 Hz into the log, and a live Foxglove WebSocket view.

- `LogFanout` stands where the controller and the campaign expect a log: it hands every message to the MCAP
  writer, offers it to the live view, and remembers the last CMM balls for the scene. It only queues.
- `ScenePublisher` is a thread that samples the controller and the drives at `rate_hz` (never the control
  thread) and logs a `foxglove.SceneUpdate` on /scene plus the commanded frame on /tf.
- `LiveView` serves the same topics with foxglove-sdk's WebSocket server in a process of its own, fed from a
  bounded queue: a slow or vanished client, a dead server or a full queue costs the loop nothing (the message is
  dropped and counted). It binds to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import multiprocessing
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from hil.log import format as fmt
from hil.view.scene import RigSnapshot, SceneEncoder
from kinematics import Geometry

logger = logging.getLogger(__name__)
SCENE_RATE_HZ = 30.0
LIVE_RATE_HZ = 30.0  # the most a high-rate topic is sent to viewers; events, samples and states always go
ALWAYS_LIVE = {fmt.TOPIC_EVENTS, fmt.TOPIC_SAMPLES, fmt.TOPIC_STATE, fmt.TOPIC_CMM_BALLS, fmt.TOPIC_CMM_POSE}


class LiveViewError(Exception):
    """The live view cannot start; says what to do."""


def _serve(host: str, port: int, inbox: Any, ready: Any) -> None:
    """The live view's own process: foxglove-sdk's WebSocket server, fed from `inbox` until None arrives."""
    import foxglove

    context = foxglove.Context()
    try:
        server = foxglove.start_server(name="stewart-hil", host=host, port=port, context=context)
    except Exception as error:  # the SDK raises its own RuntimeError subclasses
        ready.send(("error", str(error)))
        return

    def new_channel(topic: str) -> Any:
        name = fmt.TOPIC_SCHEMAS.get(topic, "")
        schema = foxglove.Schema(name=name, encoding="jsonschema", data=fmt.encode(fmt.SCHEMAS[name])) \
            if name else None
        return foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)

    # Every topic advertised before a viewer can connect: a channel made while a viewer was subscribing to the
    # ones before it could miss that viewer (seen under load: the scene's subscription answered by a status).
    channels: dict[str, Any] = {topic: new_channel(topic) for topic in fmt.TOPIC_SCHEMAS}
    ready.send(("port", int(server.port)))
    while (item := inbox.get()) is not None:
        topic, payload, log_time_ns = item
        channel = channels.get(topic)
        if channel is None:
            channel = channels[topic] = new_channel(topic)
        try:
            channel.log(fmt.encode(payload), log_time=log_time_ns)
        except Exception:  # a viewer problem must never end the live view
            logger.exception("live view: publishing on %s failed", topic)
    server.stop()


class LiveView:
    """The log's topics over the Foxglove WebSocket protocol, served by a process of its own.

    The controller's process only queues (a bounded multiprocessing queue; full means dropped and counted), so
    the WebSocket server, its JSON and its clients never take the interpreter lock from the control loop.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, queue_size: int = 4096) -> None:
        if importlib.util.find_spec("foxglove") is None:
            raise LiveViewError("the live view needs foxglove-sdk. Fix: pip install foxglove-sdk")
        context = multiprocessing.get_context("spawn")
        self._inbox = context.Queue(queue_size)
        ready, child_end = context.Pipe(duplex=False)
        self._process = context.Process(target=_serve, args=(host, port, self._inbox, child_end),
                                        name="stewart-live", daemon=True)
        self._process.start()
        if not ready.poll(30.0):
            self._process.kill()
            raise LiveViewError("the live view's server did not start within 30 s. Fix: run without --live")
        kind, value = ready.recv()
        if kind == "error":
            self._process.join(5.0)
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: {value}. Fix: choose another "
                                "--live port, or stop what holds it")
        self.host, self.port = host, int(value)
        self._last_sent: dict[str, int] = {}
        self.dropped = 0

    @property
    def url(self) -> str:
        """ws://host:port of the server."""
        return f"ws://{self.host}:{self.port}"

    def offer(self, topic: str, payload: Mapping[str, Any] | bytes, log_time_ns: int) -> None:
        """Queue a message for viewers; never blocks. High-rate topics are thinned to LIVE_RATE_HZ."""
        if topic not in ALWAYS_LIVE:
            if log_time_ns - self._last_sent.get(topic, 0) < 1e9 / LIVE_RATE_HZ:
                return
            self._last_sent[topic] = log_time_ns
        try:
            self._inbox.put_nowait((topic, payload, log_time_ns))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        """Stop the server process (idempotent)."""
        if self._process.is_alive():
            with contextlib.suppress(Exception):
                self._inbox.put(None, timeout=1.0)
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()
        self._inbox.close()
        self._inbox.join_thread()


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
        self.probe_points_mm: np.ndarray | None = None  # the last /cmm/points in the base frame

    def log(self, topic: str, payload: Mapping[str, Any] | bytes, log_time_ns: int | None = None,
            wait_s: float = 0.0) -> bool:
        """Queue one message (log time default: now, ns), waiting at most `wait_s` for the writer's room."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        accepted: bool = self.writer.log(topic, payload, t, wait_s)
        if topic == fmt.TOPIC_SAMPLES and isinstance(payload, Mapping) and payload.get("balls_base_mm"):
            self.balls_base_mm = np.asarray(payload["balls_base_mm"], dtype=np.float64)
            self.sample_readings_mm = np.asarray(payload["readings_mm"], dtype=np.float64)
        if topic == fmt.TOPIC_CMM_POINTS and isinstance(payload, Mapping):
            base = [p["point_base_mm"] for p in payload.get("points", ()) if p.get("point_base_mm") is not None]
            self.probe_points_mm = np.asarray(base, dtype=np.float64).reshape(-1, 3)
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

    def cycle_ended(self) -> None:
        """The loop's cycle is over: the writer's moment to hand its queue over."""
        self.writer.cycle_ended()

    def __getattr__(self, name: str) -> Any:  # metadata(), pending(), finish(): the writer's own
        return getattr(self.writer, name)


class ScenePublisher:
    """A thread that logs the rig's scene and the commanded frame at `rate_hz`, from the controller's state;
    `ghost` gives the pose of the ghost platform instead of the commanded one (the streamed pose, when following)."""

    def __init__(self, log: LogFanout, geometry: Geometry, controller: Any, drive_states: Callable[[], list[Any]],
                 rate_hz: float = SCENE_RATE_HZ, ghost: Callable[[], Any] | None = None) -> None:
        self.log, self.controller = log, controller
        self.ghost = ghost or (lambda: controller.commanded_pose)  # the ghost platform: the commanded pose
        self.encoder = SceneEncoder(geometry)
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
        commanded = self.ghost()
        return RigSnapshot(time.time_ns(), self.controller.measured_pose,
                           None if commanded is None else np.asarray(commanded), states, self.log.balls_base_mm,
                           self.log.sample_readings_mm, self.log.probe_points_mm)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period_s
            try:
                snap = self.snapshot()
                self.log.log(fmt.TOPIC_SCENE, self.encoder.encode(snap), snap.time_ns)
                if snap.commanded is not None:
                    self.log.log(fmt.TOPIC_TF, fmt.frame_transform(snap.commanded, snap.time_ns,
                                                                   fmt.COMMANDED_FRAME), snap.time_ns)
                self.published += 1
            except Exception:  # the picture must never stop the platform
                logger.exception("scene publisher: a snapshot failed")
