"""The controller proper: `update(now_ns)` runs one cycle; it owns no thread and never sleeps.

Each cycle, pipelined on the SYNC: take the six readings sampled on the previous cycle's SYNC (waiting at
most `readings_wait_fraction` of a period for late ones) → SYNC → trajectory set-point at `now_ns` → IK →
guarded leg set-points → FK (warm start) → measured pose → supervision, settle detection → recorder.

States: IDLE → ENABLED → MOVING ⇄ HOLDING, and STOPPING → FAULT on any fault. A controlled stop
(IEC 60204-1 category 2) commands the drives to HOLD with power on and sends no more set-points; the fault is
latched until `reset_fault()`. An operator's stop (`stop(fault=False)`) ends in IDLE with the drives
holding. Commands may come from any thread (they take `lock`); `update` comes from one (hil.loop, or a test
with its own clock).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque

import numpy as np

from drivers.errors import DriverError, StaleReadingError
from hil.recorder import Recorder
from hil.states import (
    STOPPED,
    UNDER_CONTROL,
    ControllerConfig,
    ControllerError,
    Legs,
    Logger,
    LoopStats,
    Readings,
    State,
)
from hil.supervisor import Supervisor
from hil.trajectory import PoseMove, plan_move
from kinematics import FKError, Geometry, forward_kinematics, readings_for_pose, warm_up
from kinematics.pose import Pose, pose_to_display

logger = logging.getLogger("hil.controller")
VELOCITY_WINDOW = 10  # cycles over which leg velocity is estimated for settling (filters encoder noise)


class CycleController:
    """State machine, trajectory, guards and supervision of one cycle at a time (see the module docstring)."""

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
        self._last_deadline_ns = 0

    def prepare(self) -> None:
        """Before the first cycle: compile the kinematics and attach the recorder to the bus."""
        warm_up(self.geometry)
        self.recorder.attach(self.legs)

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

    def begin_average(self, max_cycles: int = 100_000) -> None:
        """Start collecting the fresh readings of every cycle (at most `max_cycles`) while holding."""
        with self.lock:
            self._collector = []
            self._collect_target = max_cycles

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
            self._setpoints = None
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

    # --- the cycle -------------------------------------------------------------------------------------

    def update(self, now_ns: int) -> None:
        """One cycle at cycle time `now_ns` (the deadline, ns); never raises: a failure is a controlled stop."""
        self._cycle += 1
        try:
            self._update(now_ns)
        except Exception as error:  # never let the loop die: stop the platform and keep cycling
            if self._state not in (State.FAULT, State.STOPPING):  # one traceback, not 500 a second
                logger.exception("control cycle failed")
            self.stop(f"exception in the control cycle: {error!r}")
        self._last_deadline_ns = now_ns

    def cycle_done(self, deadline_ns: int, index: int, lateness_ns: int, work_ns: int, overrun: bool) -> None:
        """The loop's report on the cycle just run: timing to the log, overruns to the supervisor."""
        reason = self.supervisor.cycle_timing(overrun)
        self.recorder.cycle(deadline_ns, index, lateness_ns, work_ns, self.supervisor.overruns_in_a_row)
        if reason is not None and self._state in UNDER_CONTROL:
            self.stop(reason)

    def _update(self, now_ns: int) -> None:
        config = self.config
        previous_sync_ns, sync_deadline_ns = self._last_sync_ns, self._last_deadline_ns
        try:
            wait_s = config.readings_wait_fraction * config.period_s
            snapshot = self.legs.wait_fresh(previous_sync_ns, wait_s) if previous_sync_ns else None
        except StaleReadingError as error:
            snapshot = None
            self.stats.stale_cycles += 1
            reason = self.supervisor.stale(error)
            if reason is not None and self._state not in (State.FAULT, State.STOPPING):
                self.stop(reason)
        else:
            self.supervisor.fresh()
        self._last_sync_ns = self.legs.send_sync()
        if self._state in UNDER_CONTROL:
            self._command(now_ns)
        if self.supervisor.health_due(self._cycle) and self._state != State.FAULT:
            try:
                self.legs.check_health(config.heartbeat_timeout_s)
            except DriverError as error:
                if self._state != State.IDLE:
                    self.stop(f"node fault: {error}")
        if snapshot is None:  # node health is checked above even when the readings are stale
            return
        readings = np.asarray(snapshot.readings_mm, dtype=np.float64)
        guess = self._measured if self._measured is not None else self.geometry.home
        try:
            pose = forward_kinematics(self.geometry, readings, guess)
        except FKError as error:
            self.stats.fk_failures += 1
            if self._state not in (State.FAULT, State.STOPPING, State.IDLE):
                self.stop(f"FK failed: {error}")
            return
        self._history.append(readings)
        previous = self._history[0] if len(self._history) == self._history.maxlen else None
        with self.lock:
            self._measured = pose
            if self._collector is not None and len(self._collector) < self._collect_target:
                self._collector.append(readings)
            self.lock.notify_all()
        self._supervise(readings, previous, sync_deadline_ns)
        self.recorder.readings(previous_sync_ns, readings, snapshot.age_s, pose)

    def _command(self, deadline_ns: int) -> None:
        """Set-point of this cycle's deadline from the trajectory, through IK and the guards, to the drives."""
        with self.lock:
            move = self._move
            if move is not None:
                if self._move_start_ns == 0:
                    self._move_start_ns = deadline_ns
                elapsed = (deadline_ns - self._move_start_ns) / 1e9
                self._commanded = move.pose_at(elapsed)
                if elapsed >= move.duration:
                    self._move = None
            commanded = self._commanded
        setpoints, inside = readings_for_pose(self.geometry, commanded)
        if not inside:
            self.stop(f"set-point outside the stroke at {pose_to_display(commanded).round(3).tolist()}; not sent")
            return
        previous = self._setpoints
        if previous is not None:
            step = float(np.abs(setpoints - previous).max())
            dt = (deadline_ns - self._setpoint_deadline_ns) / 1e9
            allowed = self.config.limits.leg_velocity * dt * 1.05 + 1e-6
            if step > allowed:
                self.stop(f"set-point step {step:.3f} mm exceeds the leg rate limit ({allowed:.3f} mm per cycle); "
                          "not sent")
                return
        self.legs.send_setpoints(setpoints)
        self._setpoints = setpoints
        self._setpoint_deadline_ns = deadline_ns
        self.recorder.setpoints(deadline_ns, setpoints, commanded)
        if move is not None and self._move is None:
            self._set_state(State.HOLDING, "move done", only_from=(State.MOVING,))

    def _supervise(self, readings: Readings, previous: Readings | None, sync_deadline_ns: int) -> None:
        """Tracking-error bound and settle detection; `previous` is the reading VELOCITY_WINDOW cycles ago."""
        setpoints = self._setpoints
        if setpoints is None or self._state not in UNDER_CONTROL:
            return
        worst, reason = self.supervisor.tracking(setpoints, readings)
        if reason is not None:
            self.stop(reason)
            return
        velocity = (math.inf if previous is None
                    else float(np.abs(readings - previous).max()) * self.config.rate_hz / VELOCITY_WINDOW)
        settled = (self._state == State.HOLDING and worst <= self.config.settle_error_mm
                   and velocity <= self.config.settle_velocity_mm_s)
        with self.lock:
            if not settled:
                self._settled_since_ns = None
            elif self._settled_since_ns is None:
                self._settled_since_ns = sync_deadline_ns  # the readings were sampled on that cycle's SYNC
                self.lock.notify_all()
