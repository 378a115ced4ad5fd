"""Following a streamed pose: each cycle takes the newest sample, checks it, limits the motion toward it.

The samples come from a source on another thread (hil.follow: UDP datagrams, a trajectory file) that keeps the
newest one; `StreamFollower.step(now_ns)` runs in the cycle and never blocks. A sample outside the workspace or
the stroke is refused and counted: the target stays at the last reachable pose. The set-point moves toward the
target within the per-axis and per-leg velocity and acceleration limits of `MotionLimits` (a jump is never
followed raw), with the target's own velocity (from the last two samples) as feed-forward. `predict_s` > 0
extrapolates the sample to the cycle's time, at most that far; the sample's age is taken on the sender's
clock (its time stamp plus the least offset seen between the clocks), so that the jitter of arrival times and
samples arriving in bunches do not shake the prediction. No sample for `timeout_s` (the watchdog): the
set-point brakes to rest on its path (every axis slowing in proportion), and holds there until samples come
again; it then follows from the held pose, through the limits.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from hil.loop.trajectory import MotionLimits, Vector6, check_target
from kinematics import Geometry, LimitError, Pose, readings_for_pose

WAITING, FOLLOWING, BRAKING, HELD = "WAITING", "FOLLOWING", "BRAKING", "HELD"
MODES = (WAITING, FOLLOWING, BRAKING, HELD)
MAX_SAMPLE_GAP_S = 0.2  # two samples further apart (sender time) give no velocity
OFFSET_DRIFT_NS = 200.0  # per sample, the clock offset's estimate may rise (100 µs/s at 500 Hz: clock drift)
# The state in the feedback (docs/follow.md): the controller's state, or while following the follower's mode.
STATE_CODES = {"IDLE": 0, "ENABLED": 1, "MOVING": 2, "HOLDING": 3, "STOPPING": 4, "FAULT": 5,
               FOLLOWING: 16, WAITING: 17, BRAKING: 18, HELD: 19}
Feedback = Callable[[int, int, "Pose | None", int, int], None]  # cycle, time ns, measured pose, state code, sequence


@dataclass(frozen=True)
class StreamSample:
    """One streamed pose (mm, rad), its sender's sequence and time (s), and when it arrived (monotonic ns)."""

    sequence: int
    sender_time_s: float
    pose: Pose
    arrival_ns: int
    checked: bool = False  # the source checked it (and counted it when refused): `refused` says the outcome
    refused: str = ""  # why it is not reachable ("" when it is)


class SampleSource(Protocol):
    """What the follower reads every cycle: the newest sample so far (a plain read, no lock, never blocks); a
    source that checks each sample itself (hil.follow.UdpStream: every one, not only the newest) marks it."""

    def newest(self) -> StreamSample | None: ...


@dataclass
class FollowStats:
    """Counts of the follower (the source counts what it received, bad and late datagrams)."""

    followed: int = 0  # samples taken as the target
    outside: int = 0  # samples it refused itself (outside the workspace or the stroke; a source may count its own)
    stream_losses: int = 0  # watchdog brakes
    latency_ns: list[int] = field(default_factory=list)  # per followed sample: arrival to set-point sent


@dataclass(frozen=True)
class FollowStep:
    """What one cycle of following did: the mode, the sample (if any), the target and the limited set-point."""

    mode: str
    sequence: int  # of the sample followed (the last one taken), -1 before the first
    target: Pose | None  # the pose aimed at this cycle (the sample, predicted), None while waiting
    setpoint: Pose
    refused: str  # why this cycle's new sample was refused, or ""


class StreamFollower:
    """The set-point of each cycle while following a stream (see the module docstring); cycle thread only."""

    def __init__(self, geometry: Geometry, limits: MotionLimits, source: SampleSource, rate_hz: float,
                 timeout_s: float = 0.05, predict_s: float = 0.0, feedback: Feedback | None = None) -> None:
        self.geometry, self.limits, self.source, self.feedback = geometry, limits, source, feedback
        self.latency_taken = False  # whether the last `sent` took a latency
        self.last_refused = ""  # why the last refused sample was refused
        self.period_s = 1.0 / rate_hz
        self.timeout_ns = round(timeout_s * 1e9)
        self.predict_s = predict_s
        self.stats = FollowStats()
        self.mode = WAITING
        self._lo = geometry.stroke[:, 0] + limits.stroke_margin
        self._hi = geometry.stroke[:, 1] - limits.stroke_margin
        self._pose: Pose = np.array(geometry.home, dtype=np.float64)
        self._velocity: Vector6 = np.zeros(6)
        self._legs = readings_for_pose(geometry, self._pose)[0]
        self._leg_velocity = np.zeros(6)
        self._last_ns = 0
        self._sequence = -1
        self._sample: StreamSample | None = None
        self._target: Pose | None = None
        self._target_velocity: Vector6 = np.zeros(6)
        self._fresh_ns = 0
        self._pending_arrival_ns = 0
        self._brake: tuple[Pose, Vector6, int, float] | None = None  # start pose, velocity, start ns, duration s
        self._finishing = False  # set from another thread: brake to rest, take no more samples
        self._offset_ns = math.inf  # the least (arrival - sender time) seen: the clocks' offset plus the least delay
        self.changes: deque[tuple[int, str]] = deque(maxlen=1000)  # (cycle time ns, new mode), for the log

    def start(self, pose: Pose, now_ns: int) -> None:
        """Begin at rest at `pose` (mm, rad): the commanded pose when following starts or resumes."""
        self._pose = np.array(pose, dtype=np.float64)
        self._velocity = np.zeros(6)
        self._legs = readings_for_pose(self.geometry, self._pose)[0]
        self._leg_velocity = np.zeros(6)
        self._last_ns, self._target, self._brake = now_ns, None, None
        self._sample = None
        self._target_velocity = np.zeros(6)
        self._fresh_ns = now_ns
        self._set_mode(WAITING, now_ns)

    def _set_mode(self, mode: str, now_ns: int) -> None:
        if mode != self.mode:
            self.mode = mode
            self.changes.append((now_ns, mode))

    def finish(self) -> None:
        """From any thread: brake to rest on the path and hold there, taking no more samples (the end of a run)."""
        self._finishing = True

    @property
    def at_rest(self) -> bool:
        """Whether the set-point is at rest: held after a brake, or waiting for its first sample."""
        return self.mode == HELD or (self.mode == WAITING and self._target is None)

    def halt(self, pose: Pose, now_ns: int) -> None:
        """The drives kept `pose` meanwhile (a host stall): at rest there, following the next samples from it."""
        sequence = self._sequence
        self.start(pose, now_ns)
        self._sequence = sequence

    def reachable(self, pose: Pose) -> str:
        """'' when `pose` (mm, rad) lies in the workspace and its legs within the stroke (with margin), else why."""
        return refusal(self.geometry, self.limits, pose)

    def step(self, now_ns: int) -> FollowStep:
        """This cycle's set-point (mm, rad) at cycle time `now_ns`: take the newest sample, limit, return."""
        dt = min(max((now_ns - self._last_ns) / 1e9, 0.2 * self.period_s), 5 * self.period_s) if self._last_ns \
            else self.period_s
        previous_ns, self._last_ns = self._last_ns or now_ns - round(dt * 1e9), now_ns
        refused = "" if self._finishing else self._take(self.source.newest(), now_ns)
        lost = now_ns - self._fresh_ns > self.timeout_ns or self._finishing
        if self.mode in (FOLLOWING, WAITING) and lost and self._target is not None:
            self._begin_brake(previous_ns)  # from the last set-point, at its time
        target: Pose | None = None
        if self.mode in (BRAKING, HELD):
            target = self._braked(now_ns)
            pose = self._limit(target, np.zeros(6), dt, exact=True)
        elif self._target is not None:
            target = self._predicted(now_ns)
            pose = self._limit(target, self._target_velocity, dt)
        else:
            pose = self._pose.copy()
        return FollowStep(self.mode, self._sequence, target, pose, refused)

    def sent(self, sent_ns: int) -> None:
        """The set-point of this cycle went out at `sent_ns`: the latency of a sample followed for the first time."""
        self.latency_taken = bool(self._pending_arrival_ns)
        if self._pending_arrival_ns:
            self.stats.latency_ns.append(sent_ns - self._pending_arrival_ns)
            self._pending_arrival_ns = 0

    def cycle_end(self, cycle: int, now_ns: int, measured: Pose | None, state: str, following: bool) -> None:
        """The end of a cycle: one feedback (the measured pose, the state code, the sequence followed)."""
        if self.feedback is not None:
            code = STATE_CODES[self.mode if following else state]
            self.feedback(cycle, now_ns, measured, code, self._sequence)

    # --- the parts of a step -------------------------------------------------------------------------

    def _take(self, sample: StreamSample | None, now_ns: int) -> str:
        if sample is None or sample.sequence == self._sequence:
            return ""
        self._sequence = sample.sequence
        self._fresh_ns = now_ns
        why = sample.refused if sample.checked else self.reachable(sample.pose)
        if why:
            self.stats.outside += not sample.checked
            self.last_refused = why
            if self._target is not None:
                self._target_velocity = np.zeros(6)  # held at the last reachable pose
            return why
        previous, self._sample = self._sample, sample
        self._target_velocity = np.zeros(6)
        if previous is not None and self.mode == FOLLOWING:
            gap = sample.sender_time_s - previous.sender_time_s
            if 0.0 < gap <= MAX_SAMPLE_GAP_S:
                velocity = (sample.pose - previous.pose) / gap
                if np.all(np.abs(velocity) <= self.limits.velocity):  # a jump is no velocity
                    self._target_velocity = velocity
        self._target = sample.pose
        self._set_mode(FOLLOWING, now_ns)
        self._brake = None
        self.stats.followed += 1
        self._pending_arrival_ns = sample.arrival_ns
        offset = sample.arrival_ns - sample.sender_time_s * 1e9  # this clock - the sender's, plus the delay
        restarted = previous is not None and sample.sender_time_s <= previous.sender_time_s  # a new sender clock
        self._offset_ns = offset if restarted else min(self._offset_ns + OFFSET_DRIFT_NS, offset)
        return ""

    def _predicted(self, now_ns: int) -> Pose:
        target = self._target
        assert target is not None
        sample = self._sample
        if self.predict_s <= 0.0 or sample is None or not np.any(self._target_velocity):
            return target
        sent_ns = sample.sender_time_s * 1e9 + self._offset_ns  # when it left, on this clock (least delay)
        ahead = min(max((now_ns - sent_ns) / 1e9, 0.0), self.predict_s)
        predicted = target + self._target_velocity * ahead
        return predicted if not self.reachable(predicted) else target

    def _begin_brake(self, since_ns: int) -> None:
        """Stream lost: from the last set-point (made at `since_ns`) to rest on its path, every axis slowing in
        proportion, the one that takes longest to stop at its own deceleration."""
        self.stats.stream_losses += not self._finishing
        velocity = self._velocity.copy()
        duration = float(np.max(np.abs(velocity) / self.limits.acceleration))
        self._brake = (self._pose.copy(), velocity, since_ns, duration)
        self._set_mode(BRAKING, since_ns)
        self._target_velocity = np.zeros(6)

    def _braked(self, now_ns: int) -> Pose:
        assert self._brake is not None
        start, velocity, start_ns, duration = self._brake
        t = min((now_ns - start_ns) / 1e9, duration)
        if t >= duration:
            self._set_mode(HELD, now_ns)
            out: Pose = start + velocity * (0.5 * duration)
            return out
        braked: Pose = start + velocity * (t - (0.5 * t * t / duration if duration else 0.0))
        return braked

    def _limit(self, target: Pose, target_velocity: Vector6, dt: float, exact: bool = False) -> Pose:
        """The next set-point toward `target` within the axis and leg limits; updates the limiter's state."""
        limits, pose, velocity = self.limits, self._pose, self._velocity
        if exact:  # the brake's own profile is within the axis limits already
            wanted = (target - pose) / dt
        else:
            error = target - pose - target_velocity * dt  # what is left if the set-point moves with the target
            a_dt = limits.acceleration * dt
            catch_up = a_dt * (np.sqrt(0.25 + 2.0 * np.abs(error) / (a_dt * dt)) - 0.5)  # stops on the target
            relative = np.sign(error) * np.minimum(np.abs(error) / dt, catch_up)
            wanted = np.clip(target_velocity + relative, -limits.velocity, limits.velocity)
            wanted = velocity + np.clip(wanted - velocity, -a_dt, a_dt)
        new_velocity = self._leg_limited(pose, velocity, wanted, dt)
        candidate = pose + new_velocity * dt
        legs, _ = readings_for_pose(self.geometry, candidate)
        if np.any(legs < self._lo) or np.any(legs > self._hi):  # never out of the stroke: stay
            candidate, new_velocity, legs = pose.copy(), np.zeros(6), self._legs
        self._leg_velocity = (legs - self._legs) / dt
        self._pose, self._velocity, self._legs = candidate, new_velocity, legs
        return candidate.copy()

    def _leg_limited(self, pose: Pose, velocity: Vector6, wanted: Vector6, dt: float) -> Vector6:
        """`wanted`, or the largest step from `velocity` toward it that keeps every leg within its limits."""
        limits = self.limits
        top, change = 0.98 * limits.leg_velocity, 0.98 * limits.leg_acceleration * dt
        legs_wanted = (readings_for_pose(self.geometry, pose + wanted * dt)[0] - self._legs) / dt
        if _within(legs_wanted, self._leg_velocity, top, change):
            return wanted
        legs_kept = (readings_for_pose(self.geometry, pose + velocity * dt)[0] - self._legs) / dt
        k = 1.0  # leg rates are linear in the step, to first order: c + k·d for k in [0, 1]
        c, d = legs_kept, legs_wanted - legs_kept
        for lo, hi in ((-top, top), (self._leg_velocity - change, self._leg_velocity + change)):
            for low, high, ci, di in zip(np.broadcast_to(lo, 6), np.broadcast_to(hi, 6), c, d, strict=True):
                if di > 1e-12:
                    k = min(k, (high - ci) / di)
                elif di < -1e-12:
                    k = min(k, (low - ci) / di)
        if k >= 0.0 and _within(c + k * d, self._leg_velocity, top * 1.02, change * 1.02):
            out: Vector6 = velocity + k * (wanted - velocity)
            return out
        fastest = float(np.max(np.abs(legs_kept)))  # no step keeps both: slow down to the leg rate at least
        scaled: Vector6 = velocity * min(1.0, top / fastest) if fastest > 0 else velocity
        return scaled


def refusal(geometry: Geometry, limits: MotionLimits, pose: Pose) -> str:
    """'' when `pose` (mm, rad) lies in the workspace and its legs within the stroke (with the limits' margin),
    else why not."""
    try:
        check_target(geometry, pose)
    except LimitError as error:
        return str(error)
    legs = readings_for_pose(geometry, pose)[0]
    lo, hi = geometry.stroke[:, 0] + limits.stroke_margin, geometry.stroke[:, 1] - limits.stroke_margin
    bad = np.flatnonzero((legs < lo) | (legs > hi))
    if len(bad):
        leg = int(bad[0])
        return f"leg {leg + 1} at {legs[leg]:.2f} mm, outside its stroke [{lo[leg]:g}, {hi[leg]:g}] (with margin)"
    return ""


def _within(leg_velocity: Vector6, previous: Vector6, top: float, change: float) -> bool:
    return bool(np.all(np.abs(leg_velocity) <= top) and np.all(np.abs(leg_velocity - previous) <= change))


