"""The real-time controller as one object: the controller of hil.loop.cycle driven by the loop of hil.loop.realtime_loop.

`Controller(legs, geometry, log, config)` is a context manager: `start()` compiles the kinematics and starts
the loop thread (state IDLE: readings and FK, no set-points); the commands (enable, move_to, stop, ...) come
from any other thread, and the waits (`wait_settled`, `wait_stopped`, ...) block the caller, never the loop.
The cycle, the states and the faults are described in hil.loop.cycle and docs/controller.md.
"""

from __future__ import annotations

import time

from hil.loop.cycle import CycleController
from hil.loop.realtime_loop import ControlLoop
from hil.loop.states import (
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
from hil.loop.streaming import StreamFollower
from hil.loop.trajectory import PoseMove
from kinematics import Geometry, Pose

__all__ = ["Controller", "ControllerConfig", "ControllerError", "LoopStats", "State"]


class Controller:
    """Runs the loop on its own thread; commands (enable, move_to, stop) come from any other thread."""

    def __init__(self, legs: Legs, geometry: Geometry, log: Logger | None = None,
                 config: ControllerConfig | None = None, keep_timing: bool = False) -> None:
        self.config = config or ControllerConfig()
        self.stats = LoopStats()
        self.core = CycleController(legs, geometry, log, self.config, self.stats)
        self.loop = ControlLoop(self.core, self.config.rate_hz, self.config.spin_us, self.stats, keep_timing)
        self.legs, self.geometry, self.log = legs, geometry, log

    # --- life cycle -----------------------------------------------------------------------------------

    def start(self) -> Controller:
        """Compile the kinematics, then start the loop thread (state IDLE: readings and FK, no set-points)."""
        self.core.prepare()
        self.loop.start()
        return self

    def close(self) -> None:
        """Stop the loop thread (after a controlled stop if the platform is under control); the controller
        heartbeat goes back to the leg network's thread."""
        if self.state in UNDER_CONTROL:
            self.stop("controller closed", fault=False)
        if self.loop.stop():  # a loop that hangs on keeps the heartbeat: it stays silent, the drives' watchdog fires
            self.core.release()
            self.core.recorder.frames_after_the_last_cycle()

    def __enter__(self) -> Controller:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- state ------------------------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current state."""
        return self.core.state

    @property
    def fault_reason(self) -> str:
        """Why the controller is in FAULT ('' otherwise)."""
        return self.core.fault_reason

    @property
    def stalls(self) -> int:
        """Host stalls ridden through since start."""
        return self.core.stalls

    @property
    def host_fault(self) -> bool:
        """Whether the latched fault is the host's timing (the stall budget), not a device's."""
        return self.core.host_fault

    @property
    def measured_pose(self) -> Pose | None:
        """The latest FK pose (mm, rad), or None before the first readings."""
        return self.core.measured_pose

    @property
    def commanded_pose(self) -> Pose:
        """The current set-point pose (mm, rad)."""
        return self.core.commanded_pose

    # --- commands and waits -----------------------------------------------------------------------------

    def wait_for_readings(self, timeout_s: float = 2.0) -> Pose:
        """Block until the loop has a measured pose; ControllerError on timeout or fault."""
        core = self.core
        deadline = time.monotonic() + timeout_s
        with core.lock:
            while (pose := core.measured_pose) is None:
                if core.state == State.FAULT:
                    raise ControllerError(f"controller in FAULT: {core.fault_reason}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ControllerError(f"no encoder readings within {timeout_s} s; are the nodes OPERATIONAL?")
                core.lock.wait(remaining)
            return pose

    def enable(self, timeout_s: float = 2.0) -> None:
        """IDLE → ENABLED: set-points start at the measured pose, then the drives are enabled."""
        state = self.core.state
        if state != State.IDLE:
            raise ControllerError(f"enable() needs state IDLE, not {state.value}"
                                  + (" (call reset_fault() first)" if state == State.FAULT else ""))
        self.wait_for_readings(timeout_s)
        try:
            self.legs.enable()
        except Exception as error:
            raise ControllerError(f"the drives could not be enabled: {error}; check the CAN connection") from error
        self.core.take_over()

    def move_to(self, target: Pose) -> PoseMove:
        """Start a move to `target` (mm, rad); LimitError (nothing sent) if it is unreachable."""
        return self.core.move_to(target)

    def attach(self, follower: StreamFollower) -> None:
        """Let `follower` send its feedback every cycle from now on, before following too (state codes 0-5)."""
        self.core.attach(follower)

    def follow(self, follower: StreamFollower) -> None:
        """ENABLED or HOLDING → MOVING: the set-points follow the stream of `follower` (hil.loop.streaming)."""
        self.core.follow(follower)

    @property
    def following(self) -> bool:
        """Whether the set-points follow a stream now."""
        return self.core.following

    @property
    def follow_target(self) -> Pose | None:
        """The pose the last cycle of following aimed at (mm, rad), or None."""
        step = self.core.follow_step
        return None if step is None or step.target is None else step.target.copy()

    def wait_settled(self, timeout_s: float) -> int:
        """Wait until the move is done and the legs settled for the dwell time; ControllerError on fault/timeout.

        Returns the count of host stalls so far: the settle window lies after the last of them, so a sample
        is good if the count is the same when it has been taken.
        """
        core = self.core
        deadline = time.monotonic() + timeout_s
        dwell_ns = round(self.config.settle_dwell_s * 1e9)
        with core.lock:
            while True:
                if core.state in STOPPED:
                    raise ControllerError(f"controller stopped while settling: {core.stop_reason}")
                since = core.settled_since_ns()
                dwell_left_s = 0.05 if since is None else (since + dwell_ns - time.monotonic_ns()) / 1e9
                if dwell_left_s <= 0:
                    return core.stalls
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ControllerError(f"platform did not settle within {timeout_s} s "
                                          f"(state {core.state.value}); check the drives and tracking")
                # woken by a state change or a settle window's start (not every cycle), at the latest at its end
                core.lock.wait(min(remaining, 0.05, dwell_left_s))

    def begin_average(self, max_cycles: int = 100_000) -> None:
        """Start collecting the fresh readings of every cycle (at most `max_cycles`) while holding."""
        self.core.begin_average(max_cycles)

    def wait_average(self, cycles: int) -> int:
        """Wait until the running average holds `cycles` fresh readings, at most three times their cycles plus
        the all-stale bound; how many it holds. For an instrument that measures in fewer cycles than the average
        needs (a CMM that answers within 25 ms): the platform still holds the pose, the readings go on."""
        core = self.core
        deadline = time.monotonic() + 3 * cycles * self.config.period_s + self.config.all_stale_timeout_s
        with core.lock:
            while (count := core.average_count) < cycles and core.state not in STOPPED \
                    and (remaining := deadline - time.monotonic()) > 0:
                core.lock.wait(min(remaining, 0.05))
            return count

    def end_average(self, min_cycles: int = 1) -> tuple[Readings, Readings, int]:
        """Stop collecting: mean and standard deviation (mm) of the readings and their count."""
        return self.core.end_average(min_cycles)

    def stop(self, reason: str, fault: bool = True) -> None:
        """Controlled stop (category 2): drives HOLD, no more set-points; then FAULT (latched) or IDLE.

        From IDLE the drives are held again with `enable()`, which starts the set-points at the measured pose.
        """
        self.core.stop(reason, fault)

    def wait_stopped(self, timeout_s: float) -> State:
        """Wait (at most `timeout_s`) until a controlled stop in progress has finished; returns the state."""
        core = self.core
        deadline = time.monotonic() + timeout_s
        with core.lock:
            while core.state == State.STOPPING and (remaining := deadline - time.monotonic()) > 0:
                core.lock.wait(remaining)
            return core.state

    def reset_fault(self) -> None:
        """Clear a latched fault: drives reset and disabled, state IDLE (enable() again to move)."""
        self.core.reset_fault()

    def disable(self) -> None:
        """Drives disabled (valves closed); state IDLE, or FAULT stays latched. Not while moving."""
        self.core.disable()
