"""The recorder: turns what a cycle saw and did into log messages, and collects the CAN frames.

It only queues (hil.log.process.ProcessLogWriter: encoding, compression and the file are another process's);
with no log every call is a no-op. Frames come from the leg network's frame tap on its receive thread and on
the sender's thread into deques; a cycle takes as many as were there when it looked (append and popleft are
atomic), so a frame appended meanwhile waits for the next cycle instead of being lost with a swapped list.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from hil.log import format as fmt
from hil.loop.states import Logger, Readings
from kinematics import Pose, pose_to_display

Frame = tuple[int, int, bytes]  # (time.monotonic_ns(), CAN id, data)


class Recorder:
    """Log messages of the controller: state changes, readings, poses, set-points, CAN frames, timing."""

    def __init__(self, log: Logger | None) -> None:
        self.log = log
        self._rx: deque[Frame] = deque()
        self._tx: deque[Frame] = deque()

    def attach(self, legs: Any) -> None:
        """Record the leg network's frames (when it offers a frame tap and there is a log)."""
        add_tap = getattr(legs, "add_frame_tap", None)
        if self.log is not None and add_tap is not None:
            take = getattr(legs, "take_startup_frames", None)  # the start-up's SDO exchange, before the log
            for frame in take() if take is not None else ():
                self.frame(*frame)
            add_tap(self.frame)

    def frame(self, direction: str, can_id: int, data: bytes, t_ns: int) -> None:
        """The frame tap: one received ("rx") or sent ("tx") frame."""
        (self._rx if direction == "rx" else self._tx).append((t_ns, can_id, data))

    def state(self, state: str, previous: str, reason: str, text: str, fault: bool) -> None:
        """A state change, as /controller/state and as an event."""
        if self.log is not None:
            self.log.log(fmt.TOPIC_STATE, {"t_ns": time.monotonic_ns(), "state": state, "previous": previous,
                                           "reason": reason})
            self.log.event(text, fmt.LOG_ERROR if fault else fmt.LOG_INFO)

    def event(self, text: str, level: int = fmt.LOG_INFO) -> None:
        """A free-text event."""
        if self.log is not None:
            self.log.event(text, level)

    def readings(self, sync_ns: int, readings: Readings, age_s: Any, pose: Pose) -> None:
        """The readings of one SYNC, their ages, and the FK pose (as pose and transform)."""
        log = self.log
        if log is None:
            return
        now = time.time_ns()
        log.log(fmt.TOPIC_READINGS, {"t_ns": sync_ns, "readings_mm": readings.tolist(),
                                     "age_ns": (np.asarray(age_s) * 1e9).astype(np.int64).tolist()}, now)
        pose_message, transform = fmt.pose_and_transform(pose, now)
        log.log(fmt.TOPIC_POSE, pose_message, now)
        log.log(fmt.TOPIC_TF, transform, now)

    def setpoints(self, deadline_ns: int, setpoints: Readings, commanded: Pose) -> None:
        """The leg set-points sent on a cycle's deadline and the pose they stand for."""
        log = self.log
        if log is None:
            return
        now = time.time_ns()
        log.log(fmt.TOPIC_SETPOINTS, {"t_ns": deadline_ns, "setpoints_mm": setpoints.tolist()}, now)
        log.log(fmt.TOPIC_POSE_SETPOINT, fmt.pose_in_frame(commanded, now), now)

    def follow(self, deadline_ns: int, step: Any, measured: Pose | None, latency_ns: int) -> None:
        """One cycle of following (hil.loop.streaming.FollowStep): streamed, limited and measured poses, the
        tracking error (streamed - measured) and, for a sample followed for the first time, its latency."""
        log = self.log
        if log is None:
            return
        now = time.time_ns()
        target = step.target
        shown = None if target is None else pose_to_display(target)
        message = {"t_ns": deadline_ns, "sequence": step.sequence, "mode": step.mode,
                   "streamed_mm_deg": None if shown is None else shown.tolist(),
                   "limited_mm_deg": pose_to_display(step.setpoint).tolist(),
                   "measured_mm_deg": None if measured is None else pose_to_display(measured).tolist(),
                   "error_mm_deg": None if shown is None or measured is None
                   else (shown - pose_to_display(measured)).tolist(),
                   "latency_ns": latency_ns, "refused": step.refused}
        log.log(fmt.TOPIC_FOLLOW, message, now)
        if target is not None:
            log.log(fmt.TOPIC_FOLLOW_STREAM, fmt.pose_in_frame(target, now), now)

    def cycle(self, deadline_ns: int, index: int, lateness_ns: int, work_ns: int, overruns_in_a_row: int) -> None:
        """End of a cycle: the frames since the last one (one message per direction) and the cycle's timing."""
        log = self.log
        if log is None:
            return
        self._hand_over_frames(log, deadline_ns)
        log.log(fmt.TOPIC_TIMING, {"t_ns": deadline_ns, "cycle": index, "lateness_ns": lateness_ns,
                                   "work_ns": work_ns, "overruns_in_a_row": overruns_in_a_row})
        log.cycle_ended()

    def frames_after_the_last_cycle(self) -> None:
        """Once the loop has ended: the frames tapped since its last cycle (the drives' status that a campaign's
        end waited for, say), so that the log ends with them."""
        if self.log is not None:
            self._hand_over_frames(self.log, time.monotonic_ns())

    def _hand_over_frames(self, log: Logger, t_ns: int) -> None:
        for topic, frames in ((fmt.TOPIC_CAN_RX, self._take("rx")), (fmt.TOPIC_CAN_TX, self._take("tx"))):
            if frames:
                log.log(topic, {"t_ns": t_ns, "frames": fmt.CanFrames(frames)})  # dicts made by the writer

    def _take(self, direction: str) -> list[Frame]:
        frames = self._rx if direction == "rx" else self._tx
        return [frames.popleft() for _ in range(len(frames))]
