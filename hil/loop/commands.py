"""The controller's state machine and its commands (any thread); the cycle itself is hil.loop.cycle.

States: IDLE → ENABLED → MOVING ⇄ HOLDING, and STOPPING → FAULT on any fault. A controlled stop
(IEC 60204-1 category 2) commands the drives to HOLD with power on and sends no more set-points; the fault is
latched until `reset_fault()`. An operator's stop (`stop(fault=False)`) ends in IDLE with the drives
holding. Every command takes `lock`, a Condition that the waits of hil.loop.controller wait on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from hil.loop.recorder import Recorder
from hil.loop.states import (
    STOPPED,
    ControllerConfig,
    ControllerError,
    Legs,
    Logger,
    LoopStats,
    Readings,
    State,
)
from hil.loop.streaming import FollowStep, StreamFollower
from hil.loop.supervisor import Supervisor
from hil.loop.trajectory import PoseMove, plan_move
from kinematics import Geometry, Pose, pose_to_display

logger = logging.getLogger("hil.loop.controller")
VELOCITY_WINDOW = 10  # cycles over which leg velocity is estimated for settling (filters encoder noise)


class StateMachine:
    """States, the commanded and measured poses, and the commands that change them."""

    def __init__(self, legs: Legs, geometry: Geometry, log: Logger | None = None,
                 config: ControllerConfig | None = None, stats: LoopStats | None = None) -> None:
        self.legs = legs
        self.geometry = geometry
        self.log = log
        self.config = config or ControllerConfig()
        self.stats = stats or LoopStats()
        self.recorder = Recorder(log)
        self.supervisor = Supervisor(self.config)
        self.lock = threading.Condition()
        self._state = State.IDLE
        self._fault_reason = ""
        self._stop_reason = ""
        self._stop_fault = False
        self._move: PoseMove | None = None
        self._move_start_ns = 0
        self._commanded: Pose = np.array(geometry.home, dtype=np.float64)
        self._measured: Pose | None = None
        self._setpoints: Readings | None = None
        self._setpoint_deadline_ns = 0
        self._settled_since_ns: int | None = None
        self._collector: list[Readings] | None = None
        self._collect_target = 0
        self._history: deque[Readings] = deque(maxlen=VELOCITY_WINDOW + 1)
        self._cycle = 0
        self._last_sync_ns = 0
        self._sync_due = False  # this cycle's SYNC not sent yet (hil.loop.cycle)
        self._sync_extra: tuple[tuple[int, bytes], ...] = ()  # frames that go out behind it (the heartbeat)
        self._recent_syncs: deque[int] = deque(maxlen=max(1, self.config.stale_cycles))  # SYNC times, newest last
        self._last_deadline_ns = 0
        self._resync_cycle: int | None = None  # after a host stall: hold (or brake), then re-plan (hil.loop.cycle)
        self._host_fault = False  # the latched fault is the host's timing, not a device's
        self._follower: StreamFollower | None = None  # a stream to follow (hil.loop.streaming), once attached
        self._following = False  # whether it gives the set-points now (state MOVING)
        self.follow_step: FollowStep | None = None  # what the last cycle of following did
        self._beat: tuple[tuple[int, bytes], ...] | None = None  # the controller heartbeat, once the cycle took it
        self._beat_period_ns = -1  # its period; -1: not taken yet, 0: there is none
        self._next_beat_ns = 0
        self._recovery: threading.Thread | None = None  # drives being enabled again after their watchdog fired
        self._recovery_error: Exception | None = None

    # --- what the commands and the waits read ------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current state."""
        return self._state

    @property
    def fault_reason(self) -> str:
        """Why the controller is in FAULT ('' otherwise)."""
        return self._fault_reason

    @property
    def stop_reason(self) -> str:
        """Why the last controlled stop happened."""
        return self._stop_reason

    @property
    def host_fault(self) -> bool:
        """Whether the latched fault is the host's timing (stall budget), which no reset cures."""
        return self._host_fault

    @property
    def stalls(self) -> int:
        """Host stalls ridden through since start (read under `lock` with the settle state)."""
        return self.supervisor.stalls

    @property
    def measured_pose(self) -> Pose | None:
        """The latest FK pose (mm, rad), or None before the first readings."""
        return None if self._measured is None else self._measured.copy()

    @property
    def commanded_pose(self) -> Pose:
        """The current set-point pose (mm, rad)."""
        return self._commanded.copy()

    @property
    def last_sync_ns(self) -> int:
        """`time.monotonic_ns()` of the last SYNC sent (its readings are taken by the next cycle)."""
        return self._last_sync_ns

    def settled_since_ns(self) -> int | None:
        """Cycle time (ns) since which the platform has been settled while HOLDING, or None."""
        return self._settled_since_ns if self._state == State.HOLDING else None

    # --- commands (any thread) -----------------------------------------------------------------------

    def _set_state(self, state: State, reason: str = "", only_from: tuple[State, ...] | None = None) -> bool:
        """Change state (atomically with the `only_from` check); False when the current state is not allowed."""
        with self.lock:
            if only_from is not None and self._state not in only_from:
                return False
            previous, self._state = self._state, state
            if previous != state:  # logged before anyone waiting on the state change wakes up
                text = f"state {previous.value} -> {state.value}" + (f": {reason}" if reason else "")
                logger.log(logging.ERROR if state == State.FAULT else logging.INFO, text)
                self.recorder.state(state.value, previous.value, reason, text, state == State.FAULT)
            self.lock.notify_all()
        return True

    def take_over(self) -> None:
        """IDLE → ENABLED at the measured pose: the drives must already be enabled (Controller.enable)."""
        with self.lock:
            if self._measured is None:
                raise ControllerError("no measured pose yet: run cycles until the readings arrive")
            self._commanded = self._measured.copy()
            self._move = None
            self._setpoints = None
            self._resync_cycle = self._recovery = None
            self.supervisor.enabled()
            if not self._set_state(State.ENABLED, "holding the measured pose", only_from=(State.IDLE,)):
                raise ControllerError(f"enable() interrupted: the controller went to {self._state.value} "
                                      f"({self._stop_reason})")

    def move_to(self, target: Pose) -> PoseMove:
        """Start a move to `target` (mm, rad); LimitError (nothing sent) if it is unreachable."""
        with self.lock:
            # Not while MOVING: a new move starts at rest, so re-targeting mid-move would step the leg velocity.
            if self._state not in (State.ENABLED, State.HOLDING):
                raise ControllerError(f"move_to() needs ENABLED or HOLDING, not {self._state.value}"
                                      + (f" ({self._fault_reason})" if self._fault_reason else "")
                                      + ("; wait_settled() first" if self._state == State.MOVING else ""))
            move = plan_move(self.geometry, self._commanded, np.asarray(target, dtype=np.float64), self.config.limits)
            self._move = move
            self._move_start_ns = 0  # the first cycle that sees the move starts it on its deadline
            self._settled_since_ns = None
            self._set_state(State.MOVING, f"to {pose_to_display(move.target).round(3).tolist()} "
                                          f"in {move.duration:.2f} s")
        return move

    def attach(self, follower: StreamFollower) -> None:
        """Give the follower every cycle's end (its feedback) from now on, following or not."""
        with self.lock:
            self._follower = follower

    def follow(self, follower: StreamFollower) -> None:
        """ENABLED or HOLDING → MOVING, the set-point following `follower`'s stream from the commanded pose."""
        with self.lock:
            if self._state not in (State.ENABLED, State.HOLDING):
                raise ControllerError(f"follow() needs ENABLED or HOLDING, not {self._state.value}")
            follower.start(self._commanded, time.monotonic_ns())
            self._follower, self._following = follower, True
            self._settled_since_ns = None
            self._set_state(State.MOVING, "following the stream")

    @property
    def following(self) -> bool:
        """Whether the set-points follow a stream now."""
        return self._following

    def begin_average(self, max_cycles: int = 100_000) -> None:
        """Start collecting the fresh readings of every cycle (at most `max_cycles`) while holding."""
        with self.lock:
            self._collector = []
            self._collect_target = max_cycles

    @property
    def average_count(self) -> int:
        """Fresh readings collected since `begin_average` (0 when not averaging)."""
        with self.lock:
            return len(self._collector or [])

    def end_average(self, min_cycles: int = 1) -> tuple[Readings, Readings, int]:
        """Stop collecting: mean and standard deviation (mm) of the readings and their count."""
        with self.lock:
            values = np.array(self._collector or [])
            self._collector = None
            state, reason = self._state, self._stop_reason
        if state in STOPPED:
            raise ControllerError(f"controller stopped while sampling: {reason}")
        if len(values) < min_cycles:
            raise ControllerError(f"only {len(values)} fresh readings while sampling, {min_cycles} needed")
        if not len(values):
            return np.full(6, np.nan), np.full(6, np.nan), 0
        return values.mean(axis=0), values.std(axis=0), len(values)

    def stop(self, reason: str, fault: bool = True) -> None:
        """Controlled stop (category 2): drives HOLD, no more set-points; then FAULT (latched) or IDLE."""
        with self.lock:
            if self._state in (State.FAULT, State.IDLE):
                return
            if self._state == State.STOPPING:  # a stop is under way: a fault still makes it end in FAULT
                if fault and not self._stop_fault:
                    self._stop_fault, self._fault_reason = True, reason
                return
            self._move = None
            self._following = False
            self._setpoints = None
            self._resync_cycle = self._recovery = None  # a recovery under way ends in HOLD (hil.loop.cycle)
            if self._measured is not None:
                self._commanded = self._measured.copy()
            self._stop_reason = reason
            self._stop_fault = fault
            if fault:
                self._fault_reason = reason
            self._set_state(State.STOPPING, reason)
        try:
            self.legs.hold()
        except Exception:  # the bus may be the fault; the drives also hold on heartbeat loss
            logger.exception("could not send HOLD to the drives")
        with self.lock:
            fault, reason = self._stop_fault, self._fault_reason if self._stop_fault else reason
            self._set_state(State.FAULT if fault else State.IDLE, reason if fault else f"{reason}; drives holding")

    def reset_fault(self) -> None:
        """Clear a latched fault: drives reset and disabled, state IDLE (enable() again to move)."""
        if self._state != State.FAULT:
            return
        self.legs.reset_faults()
        with self.lock:
            self._fault_reason = ""
            self._host_fault = False
            self._measured = None  # enable() waits for a fresh pose after the reset
            self.supervisor.reset()
        self._set_state(State.IDLE, "fault reset")

    def disable(self) -> None:
        """Drives disabled (valves closed); state IDLE, or FAULT stays latched. Not while moving."""
        if self._state in (State.MOVING, State.STOPPING):
            raise ControllerError(f"disable() while {self._state.value}: stop() first")
        self.legs.disable()
        if self._state != State.FAULT:
            self._set_state(State.IDLE, "disabled")

    def _heartbeat(self, now_ns: int) -> tuple[tuple[int, bytes], ...]:
        """The controller heartbeat when it is due by the cycle's clock, to go with the SYNC: the loop takes it
        over from the leg network's thread on its first cycle, so that it falls silent when the loop stalls
        (the drives' watchdog, 0x1016); after a stall one beat, no burst. `release` hands it back."""
        if self._beat_period_ns < 0:
            taken = self.legs.take_heartbeat()
            self._beat = None if taken is None else ((taken[0], taken[1]),)
            self._beat_period_ns = 0 if taken is None else round(taken[2] * 1e9)
            self._next_beat_ns = now_ns  # the first beat now: the thread's last was at most a period ago
        if self._beat is None or now_ns < self._next_beat_ns:
            return ()
        self._next_beat_ns += self._beat_period_ns
        if self._next_beat_ns <= now_ns:
            self._next_beat_ns = now_ns + self._beat_period_ns
        return self._beat

    def release(self) -> None:
        """The loop has ended: the controller heartbeat goes back to the leg network's thread."""
        if self._beat_period_ns >= 0:
            self._beat, self._beat_period_ns, self._next_beat_ns = None, -1, 0
            self.legs.give_back_heartbeat()
