"""Fixed-rate cycle timing with absolute deadlines (no drift) and a hybrid sleep/spin wait."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class CycleTick:
    """One cycle: its index, its deadline and how late it started (ns)."""

    index: int
    deadline_ns: int
    lateness_ns: int


class CycleTimer:
    """Deadlines at start + k·period; sleeps until `spin_ns` before each, then spins, so jitter stays in µs.

    A cycle that starts after the next deadline has already passed is an overrun: the schedule skips the missed
    deadlines rather than bunching cycles together to catch up.
    """

    def __init__(self, rate_hz: float, spin_us: float = 300.0, clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not 1.0 <= rate_hz <= 2000.0:
            raise ValueError(f"cycle rate {rate_hz} Hz is outside 1..2000 Hz")
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = round(spin_us * 1e3)
        self._clock = clock  # ns; a test passes its own clock and sleep
        self._sleep = sleep  # s
        self._start_ns = clock()
        self._index = 0
        self.skipped = 0

    def wait(self) -> CycleTick:
        """Block until the next deadline; returns the tick with its lateness."""
        self._index += 1
        deadline = self._start_ns + self._index * self.period_ns
        clock = self._clock
        now = clock()
        deadline = self._skip_missed(deadline, now)
        remaining = deadline - now
        if remaining > self.spin_ns:
            self._sleep((remaining - self.spin_ns) / 1e9)
        while (now := clock()) < deadline:
            pass
        deadline = self._skip_missed(deadline, now)  # the sleep itself may have overslept whole periods
        return CycleTick(self._index, deadline, now - deadline)

    def _skip_missed(self, deadline: int, now: int) -> int:
        """Missed whole cycles (`now` a period or more past `deadline`): resynchronise to the grid."""
        if now < deadline + self.period_ns:
            return deadline
        missed = (now - deadline) // self.period_ns
        self.skipped += int(missed)
        self._index += int(missed)
        return self._start_ns + self._index * self.period_ns
