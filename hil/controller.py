"""The real-time controller: fixed-rate loop, state machine and safety, on a `drivers.legs.LegNetwork`.

Each cycle (500 Hz by default, absolute deadlines), pipelined on the SYNC:
take the six encoder readings sampled on the previous cycle's SYNC (waiting at most `readings_wait_fraction` of
a period for late ones) → SYNC → trajectory set-point → IK → guarded leg set-points → FK (warm start) →
measured pose → safety checks → records to the logger. The readings are therefore one period old, and the CAN
round trip may take up to a whole period without stalling the loop.

States: IDLE → ENABLED → MOVING ⇄ HOLDING, and STOPPING → FAULT on any fault. A controlled stop
(IEC 60204-1 category 2) commands the drives to HOLD with power on and sends no more set-points; the fault is
latched until `reset_fault()`. An operator's stop (`stop(fault=False)`, SIGINT) ends in IDLE with the drives
holding; `enable()` takes over again from the measured pose. Faults: stale encoder data for `stale_cycles` cycles, heartbeat loss, EMCY or a
drive in FAULT, FK failure, tracking error beyond its bound, `overrun_limit` overruns in a row, a set-point that
would leave the stroke or exceed the leg rate limit, and an exception anywhere in the cycle.
"""

from __future__ import annotations

import enum
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.errors import DriverError, StaleReadingError
from hil import logformat as fmt
from hil.realtime import quiet_garbage_collector
from hil.timing import CycleTimer
from hil.trajectory import MotionLimits, PoseMove, plan_move
from kinematics import FKError, Geometry, forward_kinematics, readings_for_pose, warm_up
from kinematics.pose import Pose, pose_to_display

logger = logging.getLogger(__name__)
Readings = NDArray[np.float64]  # (6,) mm
SWITCH_INTERVAL_S = 0.00005
VELOCITY_WINDOW = 10  # cycles over which leg velocity is estimated for settling (filters encoder noise)


class State(enum.Enum):
    """Controller states."""

    IDLE = "IDLE"
    ENABLED = "ENABLED"
    MOVING = "MOVING"
    HOLDING = "HOLDING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"


class ControllerError(Exception):
    """A command was refused in the current state, or the controller faulted while waiting; says why."""


class Logger(Protocol):
    """What the controller needs of a log writer (hil.logwriter.LogWriter)."""

    def log(self, topic: str, payload: dict[str, Any], log_time_ns: int | None = None) -> bool: ...

    def event(self, message: str, level: int = ..., time_ns: int | None = None) -> bool: ...


class Legs(Protocol):
    """What the controller needs of the leg network (drivers.legs.LegNetwork)."""

    def send_sync(self) -> int: ...
    def wait_fresh(self, since_ns: int, timeout_s: float) -> Any: ...
    def latest_readings(self, max_age_s: float | None = None) -> Any: ...
    def send_setpoints(self, readings_mm: Any) -> None: ...
    def enable(self) -> None: ...
    def hold(self) -> None: ...
    def disable(self) -> None: ...
    def reset_faults(self) -> None: ...
    def check_health(self, max_heartbeat_age_s: float = ...) -> None: ...


STOPPED = (State.FAULT, State.STOPPING, State.IDLE)  # states in which waiting for motion or samples ends


@dataclass(frozen=True)
class ControllerConfig:
    """Loop rate, fault thresholds and settle criteria (mm, s)."""

    rate_hz: float = 500.0
    stale_cycles: int = 5  # controlled stop after this many cycles in a row without fresh readings
    overrun_limit: int = 10  # controlled stop after this many overruns in a row
    heartbeat_timeout_s: float = 0.35
    health_every: int = 5  # cycles between node-health checks
    tracking_error_mm: float = 40.0  # |set-point − reading| bound on any leg (the servo lag at speed is ~8 mm)
    settle_velocity_mm_s: float = 0.5
    settle_error_mm: float = 0.01
    settle_dwell_s: float = 0.05
    readings_wait_fraction: float = 0.25  # of the period, waiting for late readings of the previous SYNC
    spin_us: float = 100.0  # busy-wait before each deadline (SCHED_FIFO wakes within tens of µs)
    limits: MotionLimits = field(default_factory=MotionLimits)

    @property
    def period_s(self) -> float:
        """Cycle period in s."""
        return 1.0 / self.rate_hz


@dataclass
class LoopStats:
    """Counters of the loop since start."""

    cycles: int = 0
    overruns: int = 0  # cycles whose work ended after the next deadline
    missed: int = 0  # deadlines skipped entirely
    max_lateness_ns: int = 0
    stale_cycles: int = 0
    fk_failures: int = 0
    lateness_ns: list[int] = field(default_factory=list)
    work_ns: list[int] = field(default_factory=list)


class Controller:
    """Runs the loop on its own thread; commands (enable, move_to, stop) come from any other thread."""

    def __init__(self, legs: Legs, geometry: Geometry, log: Logger | None = None,
                 config: ControllerConfig | None = None, keep_timing: bool = False) -> None:
        self.legs = legs
        self.geometry = geometry
        self.log = log
        self.config = config or ControllerConfig()
        self.stats = LoopStats()
        self._keep_timing = keep_timing
        self._lock = threading.Condition()
        self._state = State.IDLE
        self._fault_reason = ""
        self._stop_reason = ""
        self._stop_fault = False
        self._move: PoseMove | None = None
        self._move_start_ns = 0
        self._commanded: Pose = np.array(geometry.home, dtype=np.float64)
        self._measured: Pose | None = None
        self._readings: Readings | None = None
        self._setpoints: Readings | None = None
        self._settled_since_ns: int | None = None
        self._collector: list[Readings] | None = None
        self._collect_target = 0
        self._stop_thread = threading.Event()
        self._thread: threading.Thread | None = None
        self._cycle_hooks: list[Callable[[Controller], None]] = []
        self._history: deque[Readings] = deque(maxlen=VELOCITY_WINDOW + 1)
        self._last_sync_ns = 0
        self._overruns_in_a_row = 0
        self._stale_in_a_row = 0
        self._rx_frames: list[tuple[int, int, bytes]] = []
        self._tx_frames: list[tuple[int, int, bytes]] = []
        self._setpoint_deadline_ns = 0

    # --- life cycle -----------------------------------------------------------------------------------

    def start(self) -> Controller:
        """Compile the kinematics, then start the loop thread (state IDLE: readings and FK, no set-points)."""
        warm_up(self.geometry)
        add_tap = getattr(self.legs, "add_frame_tap", None)
        if self.log is not None and add_tap is not None:
            add_tap(self._log_frame)
        # The GIL is handed over every 5 ms by default: far too coarse for a 2 ms cycle next to a busy log writer.
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        quiet_garbage_collector()  # the drivers' object dictionaries etc. out of reach of full collections
        self._stop_thread.clear()
        self._thread = threading.Thread(target=self._run, name="stewart-loop", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the loop thread (after a controlled stop if the platform is under control)."""
        if self.state in (State.ENABLED, State.MOVING, State.HOLDING):
            self.stop("controller closed", fault=False)
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> Controller:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- state and commands ---------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current state."""
        return self._state

    @property
    def fault_reason(self) -> str:
        """Why the controller is in FAULT ('' otherwise)."""
        return self._fault_reason

    @property
    def measured_pose(self) -> Pose | None:
        """The latest FK pose (mm, rad), or None before the first readings."""
        return None if self._measured is None else self._measured.copy()

    @property
    def commanded_pose(self) -> Pose:
        """The current set-point pose (mm, rad)."""
        return self._commanded.copy()

    def _set_state(self, state: State, reason: str = "", only_from: tuple[State, ...] | None = None) -> bool:
        """Change state (atomically with the `only_from` check); False when the current state is not allowed."""
        with self._lock:
            if only_from is not None and self._state not in only_from:
                return False
            previous, self._state = self._state, state
            if previous != state:  # logged before anyone waiting on the state change wakes up
                now = time.monotonic_ns()
                level = fmt.LOG_ERROR if state == State.FAULT else fmt.LOG_INFO
                text = f"state {previous.value} -> {state.value}" + (f": {reason}" if reason else "")
                logger.log(logging.ERROR if state == State.FAULT else logging.INFO, text)
                if self.log is not None:
                    self.log.log(fmt.TOPIC_STATE, {"t_ns": now, "state": state.value, "previous": previous.value,
                                                   "reason": reason})
                    self.log.event(text, level)
            self._lock.notify_all()
        return True

    def wait_for_readings(self, timeout_s: float = 2.0) -> Pose:
        """Block until the loop has a measured pose; ControllerError on timeout or fault."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._measured is None:
                if self._state == State.FAULT:
                    raise ControllerError(f"controller in FAULT: {self._fault_reason}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ControllerError(f"no encoder readings within {timeout_s} s; are the nodes OPERATIONAL?")
                self._lock.wait(remaining)
            return self._measured.copy()

    def enable(self, timeout_s: float = 2.0) -> None:
        """IDLE → ENABLED: set-points start at the measured pose, then the drives are enabled."""
        if self._state != State.IDLE:
            raise ControllerError(f"enable() needs state IDLE, not {self._state.value}"
                                  + (" (call reset_fault() first)" if self._state == State.FAULT else ""))
        pose = self.wait_for_readings(timeout_s)
        try:
            self.legs.enable()
        except Exception as error:
            raise ControllerError(f"the drives could not be enabled: {error}; check the CAN connection") from error
        with self._lock:
            self._commanded = pose
            self._move = None
            self._setpoints = None
            self._overruns_in_a_row = 0  # start-up transients of the IDLE cycles do not count
            if not self._set_state(State.ENABLED, "holding the measured pose", only_from=(State.IDLE,)):
                raise ControllerError(f"enable() interrupted: the controller went to {self._state.value} "
                                      f"({self._stop_reason})")

    def move_to(self, target: Pose) -> PoseMove:
        """Start a move to `target` (mm, rad); LimitError (nothing sent) if it is unreachable."""
        with self._lock:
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

    def wait_settled(self, timeout_s: float) -> None:
        """Wait until the move is done and the legs settled for the dwell time; ControllerError on fault/timeout."""
        deadline = time.monotonic() + timeout_s
        dwell_ns = round(self.config.settle_dwell_s * 1e9)
        with self._lock:
            while True:
                if self._state in STOPPED:
                    raise ControllerError(f"controller stopped while settling: {self._stop_reason}")
                since = self._settled_since_ns
                if self._state == State.HOLDING and since is not None and time.monotonic_ns() - since >= dwell_ns:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ControllerError(f"platform did not settle within {timeout_s} s "
                                          f"(state {self._state.value}); check the drives and tracking")
                self._lock.wait(min(remaining, 0.05))

    def begin_average(self, max_cycles: int = 100_000) -> None:
        """Start collecting the fresh readings of every cycle (at most `max_cycles`) while holding."""
        with self._lock:
            self._collector = []
            self._collect_target = max_cycles

    def end_average(self, min_cycles: int = 1) -> tuple[Readings, Readings, int]:
        """Stop collecting: mean and standard deviation (mm) of the readings and their count."""
        with self._lock:
            values = np.array(self._collector or [])
            self._collector = None
            state, reason = self._state, self._stop_reason
        if state in STOPPED:
            raise ControllerError(f"controller stopped while sampling: {reason}")
        if len(values) < min_cycles:
            raise ControllerError(f"only {len(values)} fresh readings while sampling, {min_cycles} needed")
        return values.mean(axis=0), values.std(axis=0), len(values)

    def average_readings(self, cycles: int, timeout_s: float = 5.0) -> tuple[Readings, Readings]:
        """Mean and standard deviation (mm) of the next `cycles` fresh readings while holding."""
        self.begin_average(cycles)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while len(self._collector or []) < cycles and self._state not in STOPPED:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._lock.wait(remaining)
        mean, std, _ = self.end_average(cycles)
        return mean, std

    def stop(self, reason: str, fault: bool = True) -> None:
        """Controlled stop (category 2): drives HOLD, no more set-points; then FAULT (latched) or IDLE.

        From IDLE the drives are held again with `enable()`, which starts the set-points at the measured pose.
        """
        with self._lock:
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
        with self._lock:
            fault, reason = self._stop_fault, self._fault_reason if self._stop_fault else reason
            self._set_state(State.FAULT if fault else State.IDLE, reason if fault else f"{reason}; drives holding")

    def wait_stopped(self, timeout_s: float) -> State:
        """Wait (at most `timeout_s`) until a controlled stop in progress has finished; returns the state."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._state == State.STOPPING and (remaining := deadline - time.monotonic()) > 0:
                self._lock.wait(remaining)
            return self._state

    def reset_fault(self) -> None:
        """Clear a latched fault: drives reset and disabled, state IDLE (enable() again to move)."""
        if self._state != State.FAULT:
            return
        self.legs.reset_faults()
        with self._lock:
            self._fault_reason = ""
            self._measured = None  # enable() waits for a fresh pose after the reset
            self._stale_in_a_row = 0
        self._set_state(State.IDLE, "fault reset")

    def disable(self) -> None:
        """Drives disabled (valves closed); state IDLE, or FAULT stays latched. Not while moving."""
        if self._state in (State.MOVING, State.STOPPING):
            raise ControllerError(f"disable() while {self._state.value}: stop() first")
        self.legs.disable()
        if self._state != State.FAULT:
            self._set_state(State.IDLE, "disabled")

    def _log_frame(self, direction: str, can_id: int, data: bytes, t_ns: int) -> None:
        (self._rx_frames if direction == "rx" else self._tx_frames).append((t_ns, can_id, data))

    def _log_frames(self, deadline_ns: int) -> None:
        """One message per direction and cycle with the frames since the last one (list swaps are atomic)."""
        log = self.log
        if log is None:
            return
        for topic, name in ((fmt.TOPIC_CAN_RX, "_rx_frames"), (fmt.TOPIC_CAN_TX, "_tx_frames")):
            frames: list[tuple[int, int, bytes]] = getattr(self, name)
            if frames:
                setattr(self, name, [])
                log.log(topic, {"t_ns": deadline_ns,
                                "frames": [{"t_ns": t, "id": i, "data": d.hex()} for t, i, d in frames]})

    # --- the cycle ------------------------------------------------------------------------------------

    def _run(self) -> None:
        config = self.config
        timer = CycleTimer(config.rate_hz, config.spin_us)
        period_ns = timer.period_ns
        wait_s = config.readings_wait_fraction * config.period_s
        cycle = 0
        while not self._stop_thread.is_set():
            tick = timer.wait()
            cycle += 1
            try:
                self._cycle(tick.deadline_ns, wait_s, cycle)
            except Exception as error:  # never let the loop die: stop the platform and keep cycling
                if self._state not in (State.FAULT, State.STOPPING):  # one traceback, not 500 a second
                    logger.exception("control cycle failed")
                self.stop(f"exception in the control cycle: {error!r}")
            work_ns = time.monotonic_ns() - tick.deadline_ns
            overrun = work_ns > period_ns
            self._overruns_in_a_row = overruns_in_a_row = self._overruns_in_a_row + 1 if overrun else 0
            stats = self.stats
            stats.cycles += 1
            stats.overruns += int(overrun)
            stats.missed = timer.skipped
            stats.max_lateness_ns = max(stats.max_lateness_ns, tick.lateness_ns)
            if self._keep_timing:
                stats.lateness_ns.append(tick.lateness_ns)
                stats.work_ns.append(work_ns - tick.lateness_ns)
            if self.log is not None:
                self._log_frames(tick.deadline_ns)
                self.log.log(fmt.TOPIC_TIMING, {"t_ns": tick.deadline_ns, "cycle": tick.index,
                                                "lateness_ns": tick.lateness_ns,
                                                "work_ns": work_ns - tick.lateness_ns,
                                                "overruns_in_a_row": overruns_in_a_row})
            if overruns_in_a_row >= config.overrun_limit and self._state in (State.ENABLED, State.MOVING,
                                                                              State.HOLDING):
                self.stop(f"{overruns_in_a_row} cycle overruns in a row (period {period_ns / 1e6:.2f} ms)")

    def _cycle(self, deadline_ns: int, wait_s: float, cycle: int) -> None:
        config = self.config
        previous_sync_ns = self._last_sync_ns
        try:
            snapshot = self.legs.wait_fresh(previous_sync_ns, wait_s) if previous_sync_ns else None
        except StaleReadingError as error:
            snapshot = None
            self._stale_in_a_row += 1
            self.stats.stale_cycles += 1
            if self._stale_in_a_row >= config.stale_cycles and self._state not in (State.FAULT, State.STOPPING):
                self.stop(f"stale encoder data for {self._stale_in_a_row} cycles: {error}")
        else:
            self._stale_in_a_row = 0
        self._last_sync_ns = self.legs.send_sync()
        if self._state in (State.ENABLED, State.MOVING, State.HOLDING):
            self._command(deadline_ns)
        if cycle % config.health_every == 0 and self._state not in (State.FAULT,):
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
        with self._lock:
            self._measured = pose
            self._readings = readings
            if self._collector is not None and len(self._collector) < self._collect_target:
                self._collector.append(readings)
            self._lock.notify_all()
        self._supervise(readings, previous, previous_sync_ns)
        if self.log is not None:
            now = time.time_ns()
            self.log.log(fmt.TOPIC_READINGS, {"t_ns": previous_sync_ns, "readings_mm": readings.tolist(),
                                              "age_ns": (np.asarray(snapshot.age_s) * 1e9).astype(np.int64).tolist()},
                         now)
            self.log.log(fmt.TOPIC_POSE, fmt.pose_in_frame(pose, now), now)
            self.log.log(fmt.TOPIC_TF, fmt.frame_transform(pose, now), now)
        for hook in self._cycle_hooks:
            hook(self)

    def _command(self, deadline_ns: int) -> None:
        """Set-point of this cycle's deadline from the trajectory, through IK and the guards, to the drives."""
        with self._lock:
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
        if self.log is not None:
            now = time.time_ns()
            self.log.log(fmt.TOPIC_SETPOINTS, {"t_ns": deadline_ns, "setpoints_mm": setpoints.tolist()}, now)
            self.log.log(fmt.TOPIC_POSE_SETPOINT, fmt.pose_in_frame(commanded, now), now)
        if move is not None and self._move is None:
            self._set_state(State.HOLDING, "move done", only_from=(State.MOVING,))

    def _supervise(self, readings: Readings, previous: Readings | None, sync_ns: int) -> None:
        """Tracking-error bound and settle detection; `previous` is the reading VELOCITY_WINDOW cycles ago."""
        setpoints = self._setpoints
        if setpoints is None or self._state not in (State.ENABLED, State.MOVING, State.HOLDING):
            return
        error = np.abs(setpoints - readings)
        worst = float(error.max())
        if worst > self.config.tracking_error_mm:
            leg = int(np.argmax(error)) + 1
            self.stop(f"tracking error {worst:.2f} mm on leg {leg} exceeds {self.config.tracking_error_mm} mm")
            return
        velocity = (math.inf if previous is None
                    else float(np.abs(readings - previous).max()) * self.config.rate_hz / VELOCITY_WINDOW)
        settled = (self._state == State.HOLDING and worst <= self.config.settle_error_mm
                   and velocity <= self.config.settle_velocity_mm_s)
        with self._lock:
            if not settled:
                self._settled_since_ns = None
            elif self._settled_since_ns is None:
                self._settled_since_ns = sync_ns
                self._lock.notify_all()
