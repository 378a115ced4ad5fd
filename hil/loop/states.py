"""What the controller's rooms share: states, the configuration, the statistics and the hardware protocols.

The rooms (DESIGN.md, after ros2_control): the hardware interface (`Legs`, drivers.canopen.legs.LegNetwork), the
controller (hil.loop.cycle, `update(now)`, no thread), the loop (hil.loop.realtime_loop: thread, timer, real-time settings), the
supervisor (hil.loop.supervisor: decides on faults) and the recorder (hil.loop.recorder: the log). hil.loop.controller
composes them into the `Controller` façade.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from hil.loop.trajectory import MotionLimits

Readings = NDArray[np.float64]  # (6,) mm


class State(enum.Enum):
    """Controller states."""

    IDLE = "IDLE"
    ENABLED = "ENABLED"
    MOVING = "MOVING"
    HOLDING = "HOLDING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"


STOPPED = (State.FAULT, State.STOPPING, State.IDLE)  # states in which waiting for motion or samples ends
UNDER_CONTROL = (State.ENABLED, State.MOVING, State.HOLDING)  # set-points flow in these states


class ControllerError(Exception):
    """A command was refused in the current state, or the controller faulted while waiting; says why."""


@dataclass(frozen=True)
class ControllerConfig:
    """Loop rate, fault thresholds and settle criteria (mm, s)."""

    rate_hz: float = 400.0  # one 1 Mbit/s bus of CiA 408 frames stays within 70 % (docs/can-protocol.md)
    stale_cycles: int = 5  # controlled stop after this many cycles in a row without fresh readings
    heartbeat_timeout_s: float = 0.35
    health_every: int = 5  # cycles between node-health checks
    tracking_error_mm: float = 40.0  # |set-point − reading| bound on any leg (the servo lag at speed is ~8 mm)
    settle_velocity_mm_s: float = 0.5
    settle_error_mm: float = 0.01
    settle_dwell_s: float = 0.05
    readings_wait_fraction: float = 0.25  # of the period, waiting for late readings of the previous SYNC
    spin_us: float = 100.0  # busy-wait before each deadline (SCHED_FIFO wakes within tens of µs)
    late_fraction: float = 0.5  # a cycle this late (of a period, skipped deadlines included) is late
    stall_periods: float = 5.0  # a cycle this many periods late is a host stall: hold, re-plan, measure again
    stall_recovery_cycles: int = 10  # after a late cycle: six late readings are the host's, health checks wait
    all_stale_timeout_s: float = 1.0  # all six readings (or all heartbeats) late: a stall this long, then a fault
    max_stalled_fraction: float = 0.1  # a larger share of the last minute lost to host stalls stops the platform
    max_stalls_per_min: int = 300  # ... and so do more stalls than this in it (five a second)
    max_stall_s: float = 2.0  # a loop behind its deadlines this long without a break stops it (host timing)
    limits: MotionLimits = field(default_factory=MotionLimits)

    def slowed(self, factor: float) -> ControllerConfig:
        """This configuration for a machine `factor` times slower (a small board, an emulator): every bound in
        seconds `factor` times longer; bounds in cycles keep their meaning at the same rate."""
        return replace(self, heartbeat_timeout_s=self.heartbeat_timeout_s * factor,
                       all_stale_timeout_s=self.all_stale_timeout_s * factor, max_stall_s=self.max_stall_s * factor)

    def at_speed(self, fraction: float) -> ControllerConfig:
        """Moves at `fraction` (0..1] of the motion limits: velocities times it, accelerations times its square
        (the same paths, `1 / fraction` times slower), as for the first runs on a new rig."""
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"speed fraction {fraction} outside (0, 1]")
        limits = self.limits
        return replace(self, limits=replace(limits, velocity=limits.velocity * fraction,
                                            acceleration=limits.acceleration * fraction**2,
                                            leg_velocity=limits.leg_velocity * fraction,
                                            leg_acceleration=limits.leg_acceleration * fraction**2))

    @property
    def period_s(self) -> float:
        """Cycle period in s."""
        return 1.0 / self.rate_hz

    @property
    def period_ns(self) -> int:
        """Cycle period in ns."""
        return round(1e9 / self.rate_hz)


@dataclass
class LoopStats:
    """Counters since start: the loop's timing (hil.loop.realtime_loop) and the controller's readings (hil.loop.cycle)."""

    cycles: int = 0
    overruns: int = 0  # cycles whose work ended after the next deadline
    missed: int = 0  # deadlines skipped entirely
    max_lateness_ns: int = 0
    stale_cycles: int = 0
    fk_failures: int = 0
    stalls: int = 0  # host stalls ridden through (hil.loop.supervisor)
    longest_stall_ns: int = 0
    lateness_ns: list[int] = field(default_factory=list)
    work_ns: list[int] = field(default_factory=list)


class Logger(Protocol):
    """What the controller and the campaign need of a log (hil.log.writer.QueuedLog and its writers, hil.view.viewer.LogFanout)."""

    @property
    def error(self) -> BaseException | None: ...  # why the writer stopped, if it did

    def log(self, topic: str, payload: dict[str, Any], log_time_ns: int | None = None,
            wait_s: float = ...) -> bool: ...

    def event(self, message: str, level: int = ..., time_ns: int | None = None) -> bool: ...

    def cycle_ended(self) -> None: ...  # the loop's cycle is over: a moment to hand the queue over


class Legs(Protocol):
    """What the controller needs of the leg network (drivers.canopen.legs.LegNetwork)."""

    def send_sync(self, extra: Any = ...) -> int: ...
    def take_heartbeat(self) -> tuple[int, bytes, float] | None: ...
    def give_back_heartbeat(self) -> None: ...
    def wait_fresh(self, since_ns: int, timeout_s: float) -> Any: ...
    def latest_readings(self, max_age_s: float | None = None) -> Any: ...
    def send_setpoints(self, readings_mm: Any) -> None: ...
    def send_cycle(self, readings_mm: Any = ..., extra: Any = ...) -> int: ...
    def send_held(self) -> None: ...
    def enable(self) -> None: ...
    def hold(self) -> None: ...
    def disable(self) -> None: ...
    def reset_faults(self) -> None: ...
    def check_health(self, max_heartbeat_age_s: float = ...) -> None: ...
    def health(self) -> Any: ...
    def watchdog_tripped(self) -> list[int]: ...
    def wait_drive_state(self, state: Any, timeout_s: float) -> None: ...
