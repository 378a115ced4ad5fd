"""`run_follow`: the platform follows a pose stream (UDP) or a trajectory file, feeds the measured pose back, and
logs it all; behind `stewart follow`. See docs/follow.md."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.canopen.cia408 import DeviceState
from drivers.errors import DriverError
from hil.follow.trajectory_file import FileSource
from hil.follow.udp import FeedbackSender, UdpStream
from hil.log import ProcessLogWriter, software_version
from hil.log import format as fmt
from hil.loop import STATE_CODES, Controller, ControllerConfig, ControllerError, StreamFollower, refusal
from hil.run import stop_on_signals
from hil.session import Endpoints, open_legs
from hil.view import SCENE_RATE_HZ, LiveView, LogFanout, ScenePublisher
from kinematics import Geometry, geometry_to_toml, pose_to_display

logger = logging.getLogger(__name__)
POLL_S = 0.01
MODE_EVENTS = {"BRAKING": "stream lost: no sample for {timeout} ms; braking to rest on the path",
               "HELD": "at rest on the path, holding; waiting for the stream",
               "FOLLOWING": "following the stream"}


@dataclass
class FollowSettings:
    """What to follow and how: a bound UDP socket or a trajectory file, the feedback address, the watchdog."""

    sock: socket.socket | None = None  # bound (hil.follow.udp.bind_udp), so that a port in use fails first
    feedback: tuple[str, int] | None = None
    trajectory: tuple[Any, Any] | None = None  # (times s, poses mm rad) of hil.follow.load_trajectory
    loop: bool = False
    stream_timeout_s: float = 0.05
    predict_s: float = 0.0
    duration_s: float | None = None  # stop after this long following (None: at a signal, or the file's end)
    scene_hz: float = SCENE_RATE_HZ
    move_timeout_s: float = 30.0  # --file: the move to the first sample


@dataclass
class FollowReport:
    """What `run_follow` did: the counts of samples, the latency, the cycles and feedbacks, the end state."""

    log_path: Path
    received: int = 0
    followed: int = 0
    outside: int = 0
    bad: int = 0
    late: int = 0
    stream_losses: int = 0
    latency_ms: list[float] = field(default_factory=list)
    cycles: int = 0
    feedback_sent: int = 0
    state: str = ""
    fault: str = ""
    stopped_by: str = ""

    def latency_percentile(self, q: float) -> float:
        """The q-th percentile (0..100) of the arrival-to-set-point latency in ms (NaN without samples)."""
        return float(np.percentile(self.latency_ms, q)) if self.latency_ms else float("nan")

    def summary(self) -> str:
        """The one summary line of docs/follow.md."""
        return (f"samples: received {self.received}, followed {self.followed}, outside {self.outside}, "
                f"bad {self.bad}, late {self.late}; latency p50 {self.latency_percentile(50):.2f} ms, "
                f"p99 {self.latency_percentile(99):.2f} ms")


def run_follow(endpoints: Endpoints, geometry: Geometry, settings: FollowSettings, output: Path,
               controller_config: ControllerConfig | None = None, geometry_source: str = "",
               live: LiveView | None = None, time_scale: float = 1.0,
               on_ready: Callable[[str], None] | None = None) -> FollowReport:
    """Follow the stream (or play the file) until a signal, `duration_s` or the file's end; then brake to rest on
    the path, stop (drives HOLD) and close the log. `on_ready` gets one line when following has begun."""
    config = controller_config or ControllerConfig()
    metadata = {
        fmt.META_SOFTWARE: {"name": "stewart-hil", "version": software_version(), "format": fmt.FORMAT_VERSION},
        fmt.META_GEOMETRY: {"toml": geometry_to_toml(geometry), "path": geometry_source},
        fmt.META_CONFIG: {"rate_hz": str(config.rate_hz), "can_interface": endpoints.can_interface,
                          "can_channel": endpoints.can_channel, "mode": "follow",
                          "stream_timeout_s": str(settings.stream_timeout_s), "predict_s": str(settings.predict_s)},
    }
    report = FollowReport(output)
    stop = threading.Event()
    file_source = FileSource(*settings.trajectory, loop=settings.loop) if settings.trajectory is not None else None
    feedback = FeedbackSender(settings.feedback) if settings.feedback is not None else None
    with ProcessLogWriter(output, metadata=metadata, time_scale=time_scale) as writer, \
            contextlib.ExitStack() as stack:
        log = LogFanout(writer, live)
        limits = config.limits
        stream = (UdpStream(settings.sock, log, lambda pose: refusal(geometry, limits, pose))
                  if settings.sock is not None else None)
        source = stream if stream is not None else file_source
        assert source is not None, "give a socket or a trajectory"
        follower = StreamFollower(geometry, limits, source, config.rate_hz, settings.stream_timeout_s,
                                  settings.predict_s, feedback)
        if feedback is not None:
            stack.callback(feedback.close)
        strokes = [(float(lo), float(hi)) for lo, hi in geometry.stroke]
        _bus, legs = stack.enter_context(open_legs(endpoints, time_scale, strokes))
        controller = Controller(legs, geometry, log, config)
        controller.attach(follower)  # feedback from the first cycle on

        def on_signal(why: str) -> None:
            report.stopped_by = why
            if not controller.following:  # the first move: stopped at once; following: braked by the loop below
                controller.stop(why, fault=False)

        def ghost() -> Any:
            return controller.follow_target if controller.following else controller.commanded_pose

        scene = (ScenePublisher(log, geometry, controller, legs.drive_states, settings.scene_hz, ghost)
                 if settings.scene_hz > 0 else None)
        stack.enter_context(controller)
        stack.enter_context(stop_on_signals(stop, on_signal))
        if scene is not None:
            stack.enter_context(scene)
        if stream is not None:
            stack.enter_context(stream)
        controller.enable(2.0 * time_scale)
        started = _start(controller, follower, file_source, settings, stop, log)
        if started:
            if on_ready is not None:
                where = (f"listening on {stream.address[0]}:{stream.address[1]}" if stream is not None
                         else f"playing {file_source.duration if file_source else 0:.3f} s"
                              f"{' in a loop' if settings.loop else ''}")
                on_ready(f"follow: {where}")
            _follow(controller, follower, file_source, settings, stop, log)
        _finish(controller, follower, time_scale, log)
        try:
            legs.wait_drive_state(DeviceState.HOLD, 1.0 * time_scale)
        except DriverError as error:
            logger.warning("at the end of following: %s", error)
        report.cycles = controller.stats.cycles
        report.state, report.fault = controller.state.value, controller.fault_reason
        stats = follower.stats
        report.followed, report.outside, report.stream_losses = stats.followed, stats.outside, stats.stream_losses
        report.latency_ms = [n / 1e6 for n in stats.latency_ns]
        if stream is not None:
            counts = stream.counts
            report.received, report.bad, report.late = counts.received, counts.bad, counts.late
            report.outside += counts.outside
        else:
            report.received = stats.followed + stats.outside
        report.feedback_sent = feedback.sent if feedback is not None else 0
        log.event(report.summary() + (f"; stopped by {report.stopped_by}" if report.stopped_by else ""))
    return report


def _start(controller: Controller, follower: StreamFollower, file_source: FileSource | None,
           settings: FollowSettings, stop: threading.Event, log: LogFanout) -> bool:
    """Follow from the held pose; a file starts with a move to its first sample. False if stopped meanwhile."""
    if file_source is not None:
        first = file_source.poses[0]
        controller.move_to(first)
        log.event(f"moving to the trajectory's first sample {pose_to_display(first).round(3).tolist()}")
        try:
            controller.wait_settled(settings.move_timeout_s)
        except ControllerError:
            if stop.is_set():
                return False
            raise
        file_source.start()
    if stop.is_set():
        return False
    controller.follow(follower)
    return True


def _follow(controller: Controller, follower: StreamFollower, file_source: FileSource | None,
            settings: FollowSettings, stop: threading.Event, log: LogFanout) -> None:
    """Wait for the end (a signal, the duration, the file's end, a fault), logging the follower's changes."""
    end = None if settings.duration_s is None else time.monotonic() + settings.duration_s
    outside = 0
    while not stop.wait(POLL_S):
        while follower.changes:
            _, mode = follower.changes.popleft()
            text = MODE_EVENTS.get(mode)
            if text:
                log.event(text.format(timeout=round(settings.stream_timeout_s * 1e3)),
                          fmt.LOG_WARNING if mode == "BRAKING" else fmt.LOG_INFO)
        if end is not None and time.monotonic() >= end:
            break
        if file_source is not None and file_source.done():
            break
        if not controller.following:
            break  # a fault or a stop: the controller says why in the log
        if follower.stats.outside != outside:
            log.event(f"{follower.stats.outside - outside} samples refused (outside: {follower.stats.outside}), "
                      f"held at the last reachable pose: {follower.last_refused}", fmt.LOG_WARNING)
            outside = follower.stats.outside


def _finish(controller: Controller, follower: StreamFollower, time_scale: float, log: LogFanout) -> None:
    """Brake to rest on the path (when following), then a controlled stop with the drives holding."""
    if controller.following:
        follower.finish()
        deadline = time.monotonic() + 2.0 * time_scale
        while controller.following and not follower.at_rest and time.monotonic() < deadline:
            time.sleep(POLL_S)
        time.sleep(0.05)  # a few cycles at rest
    controller.stop("follow over", fault=False)
    controller.wait_stopped(2.0 * time_scale)
    log.event(f"follow over; the drives hold (state code {STATE_CODES.get(controller.state.value, -1)})")
