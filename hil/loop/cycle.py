"""The controller proper: `update(now_ns)` runs one cycle; it never sleeps nor waits on an SDO answer (the one
thread it starts brings drives back after their watchdog fired, `_recover`).

Each cycle, pipelined on the SYNC: take the six readings sampled on the previous cycle's SYNC (waiting at
most `readings_wait_fraction` of a period for late ones) → SYNC, with the controller heartbeat when due →
set-point at `now_ns` (the trajectory, or the streamed pose while following: hil.loop.streaming; commanding
nothing, the drives' RPDOs as last sent) → IK → guarded leg set-points → FK (warm start) →
measured pose → supervision, settle detection → recorder; and the follower's feedback, once one is attached.
The states and commands are hil.loop.commands; `update` comes from one thread (hil.loop.realtime_loop, or a test with its own
clock), the commands from any.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np

from drivers.canopen.cia408 import DeviceState
from drivers.errors import DriverError, HeartbeatLost, StaleReadingError
from hil.log import format as fmt
from hil.loop.commands import VELOCITY_WINDOW, StateMachine, logger
from hil.loop.states import UNDER_CONTROL, Readings, State
from hil.loop.trajectory import BrakingMove, plan_move
from kinematics import (
    FKError,
    LimitError,
    Pose,
    forward_kinematics,
    pose_to_display,
    readings_for_pose,
    warm_up,
)

RESYNC_TIMEOUT_S = 0.25  # after a stall or a brake's stop, at most this long to reach the held set-point
RECOVERED_REPORT_S = 1.0  # drives enabled again after their watchdog fired: their status TPDO says ACTIVE within


class CycleController(StateMachine):
    """One cycle at a time: readings, SYNC, set-points, FK, supervision (see the module docstring)."""

    def prepare(self) -> None:
        """Before the first cycle: compile and rehearse the cycle's computations, attach the recorder to the bus.

        No start-up storm: numba compiles (or loads from its cache) one version of a kernel per argument type,
        and the geometry's read-only arrays are another type than the cycle's own, so a first FK or IK on the
        cycle's arrays used to cost 15-45 ms inside the first cycles after the loop took the drives.
        """
        geometry = self.geometry
        warm_up(geometry)
        home = np.array(geometry.home, dtype=np.float64)  # writable, as the cycle's poses are
        readings, _ = readings_for_pose(geometry, home)
        pose = forward_kinematics(geometry, np.asarray(readings, dtype=np.float64), geometry.home)  # first guess
        pose = forward_kinematics(geometry, readings.copy(), pose)  # warm start
        move = plan_move(geometry, pose, pose + np.array([1.0, 0, 0, 0, 0, 0]), self.config.limits)
        for sample in (pose.copy(), move.pose_at(0.001), move.pose_at(move.duration)):
            readings_for_pose(geometry, sample)
        fmt.pose_in_frame(pose, 0)
        fmt.frame_transform(pose, 0)
        self.recorder.attach(self.legs)


    # --- the cycle -------------------------------------------------------------------------------------

    def update(self, now_ns: int, late_ns: int = 0) -> None:
        """One cycle at cycle time `now_ns` (its deadline, ns), started `late_ns` after it; never raises: a
        failure is a controlled stop."""
        self._cycle += 1
        try:
            self._timing(now_ns, late_ns)
            self._update(now_ns)
            self._stall_ended()
            if self._follower is not None:  # feedback every cycle, whatever the state
                self._follower.cycle_end(self._cycle, now_ns, self._measured, self._state.value, self._following)
        except Exception as error:  # never let the loop die
            with contextlib.suppress(Exception):  # the cycle's SYNC before the stop, as when it went out first
                self._sync()
            self._cycle_failed(error)
        self._last_deadline_ns = now_ns

    def cycle_done(self, deadline_ns: int, index: int, lateness_ns: int, work_ns: int, overrun: bool) -> None:
        """The loop's report on the cycle just run: timing to the log, overruns counted (ridden through); never
        raises, as `update`."""
        try:
            self.supervisor.cycle_timing(overrun)
            self.recorder.cycle(deadline_ns, index, lateness_ns, work_ns, self.supervisor.overruns_in_a_row)
        except Exception as error:
            self._cycle_failed(error)

    def _cycle_failed(self, error: Exception) -> None:
        """A bug in the cycle: stop the platform and keep cycling; one traceback, not 500 a second."""
        if self._state not in (State.FAULT, State.STOPPING):
            logger.exception("control cycle failed")
        self.stop(f"exception in the control cycle: {error!r}")

    def _timing(self, now_ns: int, late_ns: int) -> None:
        """Host stalls of the loop: ridden through; over the budget, a stop."""
        last = self._last_deadline_ns
        behind_ns = (now_ns - last - self.config.period_ns if last else 0) + late_ns
        self._host_event(self.supervisor.timing(self._cycle, behind_ns, now_ns), now_ns)

    def _host_event(self, reason: str | None, now_ns: int) -> None:
        """While a stall goes on: restart the settle window. If the loop itself was held up, hold the set-point
        the drives kept (a brake under way included) and re-plan once it is over. If only the readings are
        missing while the loop runs (the far end may stand still: a simulator's process, an adapter), a move in
        progress is braked from this cycle's deadline to rest on its path within the motion limits, held there,
        and re-planned to its target once readings show the legs at that set-point. Over the budget, a stop."""
        supervisor = self.supervisor
        if supervisor.stalled_now:
            with self.lock:  # a settle window or a velocity estimate must not span a stall
                self._settled_since_ns = None
                self._history.clear()
                move = self._move
                if supervisor.loop_stalled_now and self._state in UNDER_CONTROL:
                    if isinstance(move, BrakingMove):  # the drives kept the last set-point: no brake to finish
                        self._move = move.original  # the re-plan goes to its target
                    self._resync_cycle = self._cycle  # hold the set-point; re-plan once it is over
                elif self._state == State.MOVING and move is not None:
                    if self._resync_cycle is None:  # the set-points follow the move: bring it to rest
                        start_ns = self._move_start_ns or now_ns  # not started yet: braked at its start
                        self._move = move.braking((now_ns - start_ns) / 1e9)
                        self._move_start_ns = now_ns  # bumpless: this cycle's set-point is the move's own
                        self._resync_cycle = self._cycle
                    elif isinstance(move, BrakingMove):  # braking or braked already: the wait restarts
                        self._resync_cycle = self._cycle
                self.lock.notify_all()
        if reason is not None and self._state in UNDER_CONTROL:
            self._host_fault = True
            self.stop(reason)

    def _stall_ended(self) -> None:
        supervisor = self.supervisor
        stall = supervisor.end_cycle()
        if stall is None:
            return
        self.stats.stalls, self.stats.longest_stall_ns = supervisor.stalls, supervisor.longest_stall_ns
        what = (f"the loop {stall.missed} deadlines behind" if stall.behind_ns else "")
        if stall.readings_cycles:
            what += (" and " if what else "") + f"{stall.readings_cycles} cycles without readings"
        self.recorder.event(f"host stall ridden through: {stall.length_ns(self.config.period_ns) / 1e6:.1f} ms "
                            f"({what}); {supervisor.stalls} stalls so far", fmt.LOG_WARNING)

    def _update(self, now_ns: int) -> None:
        config = self.config
        previous_sync_ns, sync_deadline_ns = self._last_sync_ns, self._last_deadline_ns
        try:
            wait_s = config.readings_wait_fraction * config.period_s
            snapshot = self.legs.wait_fresh(previous_sync_ns, wait_s) if previous_sync_ns else None
        except StaleReadingError as error:
            snapshot = None
            self.stats.stale_cycles += 1
            stamps = self.legs.latest_readings().timestamps_ns  # the last fresh reading of each leg
            oldest = self._recent_syncs[0] if self._recent_syncs else 0
            silent = tuple(leg for leg in error.legs if stamps[leg - 1] < oldest)  # answered none of the last k
            reason, host = self.supervisor.stale(error, self._cycle, now_ns, silent)
            self._host_event(reason if host else None, now_ns)
            if reason is not None and not host and self._state not in (State.FAULT, State.STOPPING):
                self.stop(reason)
        else:
            self.supervisor.fresh()
        self._sync_due, self._sync_extra = True, self._heartbeat(now_ns)
        under_control = self._state in UNDER_CONTROL
        if under_control:
            self._command(now_ns)
        self._sync()  # no set-points this cycle: the SYNC alone
        if not under_control and self._state != State.STOPPING:  # commanding nothing: the RPDOs go on as last sent
            self.legs.send_held()
        heartbeat_s = self.supervisor.heartbeat_limit(self._cycle)
        if heartbeat_s is not None and self._state != State.FAULT:
            self._check_health(heartbeat_s, now_ns)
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
        with self.lock:  # waiters woken for a first pose or an average's reading, not on every cycle
            first = self._measured is None
            self._measured = pose
            if self._collector is not None and len(self._collector) < self._collect_target:
                self._collector.append(readings)
                first = True
            if first:
                self.lock.notify_all()
        if self._resync_cycle is not None and self._cycle > self._resync_cycle:  # readings from after the stall
            self._resync(pose, readings, now_ns)
        self._supervise(readings, previous, sync_deadline_ns)
        self.recorder.readings(previous_sync_ns, readings, snapshot.age_s, pose)

    def _check_health(self, heartbeat_s: float, now_ns: int) -> None:
        """Node health; heartbeats late while no node is heard are the link's or the host's, not a node's loss."""
        reason: str | None = None
        try:
            try:
                self.legs.check_health(heartbeat_s)
            except HeartbeatLost:
                health = self.legs.health()
                late = [f for f in health.node_faults(heartbeat_s) if isinstance(f, HeartbeatLost)]
                reason = self.supervisor.heartbeats_late(late, health.nodes, heartbeat_s, now_ns)
                self.legs.check_health(math.inf)  # EMCY and drive faults behind the first late heartbeat
            else:
                self.supervisor.heartbeats_fresh()
        except DriverError as error:
            reason = str(error)
            if self._resync_cycle is not None and (self._recovery is not None or self.legs.watchdog_tripped()):
                reason = None  # drives that their own watchdog stopped during the stall: the re-sync resets them
        if reason is not None and self._state != State.IDLE:
            self.stop(f"node fault: {reason}")

    def _resync(self, pose: Pose, readings: Readings, now_ns: int) -> None:
        """After a stall, once the readings show the platform at the set-point held meanwhile: the move goes
        on, re-planned from rest at the measured pose (bumpless: the next set-point is where the legs are).

        A brake (a stall of the readings alone) is finished first: re-planned from rest mid-brake, the path rate
        would jump to 0. Drives that their own watchdog stopped (a fault with EMCY 0x8130: valves fail-safe,
        legs locked where they were) are reset and enabled again first, at the measured readings (`_recover`).
        """
        with self.lock:
            move = self._move
            if isinstance(move, BrakingMove) and now_ns - self._move_start_ns < move.duration * 1e9:
                self._resync_cycle = self._cycle  # still braking: the wait for the legs starts at its stop
                return
        held, since = self._setpoints, self._resync_cycle or 0
        tripped = self._recovery is not None or bool(self.legs.watchdog_tripped())
        if tripped and not self._recover(readings):
            return
        converged = tripped or held is None or float(np.abs(held - readings).max()) <= self.config.settle_error_mm
        if not converged and self._cycle - since < RESYNC_TIMEOUT_S * self.config.rate_hz:
            return
        with self.lock:
            self._resync_cycle = None
            if converged:  # the legs are where the readings say: the guard's reference for the next set-point
                self._setpoints = readings.copy()
            move = self._move
            if move is None or self._state != State.MOVING:
                return
            start = pose if converged else self._commanded  # not there in time: go on from the held set-point
            try:
                self._move = plan_move(self.geometry, start, move.target, self.config.limits)
            except LimitError as error:
                self._move = None
                reason = f"the move could not be re-planned after a host stall: {error}"
            else:
                self._move_start_ns = 0
                self._commanded = start.copy()
                return
        self.stop(reason)

    def _sync(self, setpoints: Readings | None = None) -> None:
        """The cycle's SYNC, once, with `setpoints` in the same batch (one write per bus); after it, set-points
        alone. Sent before anything that stops the platform, as the SYNC came first when it went out alone."""
        if self._sync_due:
            self._sync_due = False
            try:
                sync_ns = self.legs.send_cycle(setpoints, self._sync_extra)
            except ValueError:  # set-points refused before any frame was made: the SYNC goes out alone
                self._sync_due = True
                self._sync()
                raise
            self._last_sync_ns = sync_ns
            self._recent_syncs.append(sync_ns)
        elif setpoints is not None:
            self.legs.send_setpoints(setpoints)

    def _recover(self, readings: Readings) -> bool:
        """Drives that their watchdog stopped: reset and enabled again at the measured readings (hold set-points
        by SDO, each step's status word checked: LegNetwork.reset_faults and enable) on a thread of their own, as
        the profile's steps take SDO round trips that would stall the loop. Meanwhile the loop repeats their
        RPDOs as the recovery last sent them and holds the measured readings as its own reference. True once
        their status TPDOs say ACTIVE again."""
        recovery = self._recovery
        if recovery is None:
            tripped = self.legs.watchdog_tripped()
            self.recorder.event(f"the drives of legs {tripped} stopped on their watchdog during the stall; "
                                "resetting and enabling them again at the measured pose", fmt.LOG_WARNING)
            with self.lock:
                self._setpoints = readings.copy()  # legs locked where they are: the tracking reference
            self._recovery_error = None
            self._recovery = threading.Thread(target=self._reenable, name="stewart-drive-recovery", daemon=True)
            self._recovery.start()
            return False
        if recovery.is_alive():
            return False
        self._recovery, error = None, self._recovery_error
        if error is not None:
            self.stop(f"the drives could not be enabled again after their watchdog fired: {error}")
            return False
        return True

    def _reenable(self) -> None:
        try:
            self.legs.reset_faults()
            self.legs.enable()
            self.legs.wait_drive_state(DeviceState.ACTIVE, RECOVERED_REPORT_S)  # no stale fault left for the health
            if self._state not in UNDER_CONTROL:  # stopped meanwhile: the enable must not outlast the stop's HOLD
                self.legs.hold()
        except Exception as error:  # the loop's next cycle stops with it
            self._recovery_error = error

    def _command(self, deadline_ns: int) -> None:
        """Set-point of this cycle's deadline from the trajectory, through IK and the guards, to the drives."""
        braking = isinstance(self._move, BrakingMove)  # a brake is followed to its stop, and held there
        if self._resync_cycle is not None and not braking:  # after a stall the drives keep the set-point they hold
            held = self._setpoints  # read once: a command on another thread may clear it meanwhile
            if self._following and self._follower is not None:  # at rest at the held pose, then following again
                self._follower.halt(self._commanded, deadline_ns)
            if self._recovery is not None:  # the recovery steps the drives: their RPDOs as it last sent them
                self._sync()
                self.legs.send_held()
            elif held is not None:
                self._sync(held)
                self._setpoint_deadline_ns = deadline_ns
                self.recorder.setpoints(deadline_ns, held, self._commanded)
            return
        with self.lock:
            move = self._move
            if move is not None:
                if self._move_start_ns == 0:
                    self._move_start_ns = deadline_ns
                elapsed = (deadline_ns - self._move_start_ns) / 1e9
                self._commanded = move.pose_at(elapsed)
                if elapsed >= move.duration and not isinstance(move, BrakingMove):  # a brake's stop: still MOVING
                    self._move = None
            elif self._following and self._follower is not None:
                followed = self._follower.step(deadline_ns)
                self.follow_step, self._commanded = followed, followed.setpoint
            commanded = self._commanded
            follower = self._follower if self._following else None
        setpoints, inside = readings_for_pose(self.geometry, commanded)
        if not inside:
            self._sync()
            self.stop(f"set-point outside the stroke at {pose_to_display(commanded).round(3).tolist()}; not sent")
            return
        previous = self._setpoints
        if previous is not None:
            step = float(np.abs(setpoints - previous).max())
            dt = (deadline_ns - self._setpoint_deadline_ns) / 1e9
            allowed = self.config.limits.leg_velocity * dt * 1.05 + 1e-6
            if step > allowed:
                self._sync()
                self.stop(f"set-point step {step:.3f} mm exceeds the leg rate limit ({allowed:.3f} mm per cycle); "
                          "not sent")
                return
        self._sync(setpoints)
        if follower is not None:
            follower.sent(time.monotonic_ns())
        self._setpoints = setpoints
        self._setpoint_deadline_ns = deadline_ns
        self.recorder.setpoints(deadline_ns, setpoints, commanded)
        if follower is not None and self.follow_step is not None:
            latency = follower.stats.latency_ns[-1] if follower.latency_taken else -1
            self.recorder.follow(deadline_ns, self.follow_step, self._measured, latency)
        if move is not None and self._move is None:
            self._set_state(State.HOLDING, "move done", only_from=(State.MOVING,))

    def _supervise(self, readings: Readings, previous: Readings | None, sync_deadline_ns: int) -> None:
        """Tracking-error bound and settle detection; `previous` is the reading VELOCITY_WINDOW cycles ago."""
        setpoints = self._setpoints
        if setpoints is None or self._state not in UNDER_CONTROL or self._recovery is not None:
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
