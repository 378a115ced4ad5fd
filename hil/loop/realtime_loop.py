"""The real-time loop: the thread, the cycle timer, the process-wide real-time settings and the statistics.

It calls `update(deadline_ns)` of a controller (hil.loop.cycle) on every deadline of a `hil.loop.timing.CycleTimer`,
measures how late each cycle started and how long its work took, and reports both back (`cycle_done`).
While it runs, the interpreter hands the GIL over every 50 µs and the garbage collector's heap is frozen
(hil.realtime); both are restored when it stops. SCHED_FIFO is set for the whole process by the caller
(`hil.realtime.enable_realtime`, before any thread starts), so that the bus's receive thread inherits it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

from hil.loop.states import LoopStats
from hil.loop.timing import CycleTimer
from hil.realtime import RealtimeSettings

logger = logging.getLogger(__name__)


class Cycle(Protocol):
    """What the loop drives (hil.loop.cycle.CycleController)."""

    def update(self, now_ns: int, late_ns: int = ...) -> None: ...

    def cycle_done(self, deadline_ns: int, index: int, lateness_ns: int, work_ns: int, overrun: bool) -> None: ...


class ControlLoop:
    """Runs `cycle.update` at `rate_hz` on its own thread; `keep_timing` keeps every lateness and work time."""

    def __init__(self, cycle: Cycle, rate_hz: float, spin_us: float, stats: LoopStats | None = None,
                 keep_timing: bool = False) -> None:
        self.cycle = cycle
        self.rate_hz = rate_hz
        self.spin_us = spin_us
        self.stats = stats or LoopStats()
        self.keep_timing = keep_timing
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._settings = RealtimeSettings()

    @property
    def running(self) -> bool:
        """Whether the loop thread is running."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Apply the real-time settings and start the thread."""
        self._settings.apply()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="stewart-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Stop the thread after its current cycle and restore the settings (idempotent); False if it hangs on."""
        self._stop.set()
        ended = True
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            if self._thread.is_alive():
                logger.error("the control loop thread did not stop within %.1f s", timeout_s)
                ended = False
            self._thread = None
            self._settings.restore()
        return ended

    def _run(self) -> None:
        timer = CycleTimer(self.rate_hz, self.spin_us)
        period_ns = timer.period_ns
        stats, cycle = self.stats, self.cycle
        while not self._stop.is_set():
            tick = timer.wait()
            cycle.update(tick.deadline_ns, tick.lateness_ns)
            work_ns = time.monotonic_ns() - tick.deadline_ns
            overrun = work_ns > period_ns
            stats.cycles += 1
            stats.overruns += int(overrun)
            stats.missed = timer.skipped
            stats.max_lateness_ns = max(stats.max_lateness_ns, tick.lateness_ns)
            if self.keep_timing:
                stats.lateness_ns.append(tick.lateness_ns)
                stats.work_ns.append(work_ns - tick.lateness_ns)
            cycle.cycle_done(tick.deadline_ns, tick.index, tick.lateness_ns, work_ns - tick.lateness_ns, overrun)
