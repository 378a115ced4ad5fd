"""The supervisor: decides, cycle by cycle, whether what the controller saw is a fault (and says why).

It holds no thread, sends nothing and never stops the platform itself: each check returns the reason for a
controlled stop, or None. The controller (hil.cycle) acts on it.
"""

from __future__ import annotations

import numpy as np

from drivers.errors import StaleReadingError
from hil.states import ControllerConfig, Readings


class Supervisor:
    """Fault decisions on stale readings, overruns and tracking error, with their counters."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        self.stale_in_a_row = 0
        self.overruns_in_a_row = 0

    def fresh(self) -> None:
        """All six readings of the last SYNC arrived."""
        self.stale_in_a_row = 0

    def stale(self, error: StaleReadingError) -> str | None:
        """No fresh readings this cycle: a stop after `stale_cycles` cycles in a row."""
        self.stale_in_a_row += 1
        if self.stale_in_a_row >= self.config.stale_cycles:
            return f"stale encoder data for {self.stale_in_a_row} cycles: {error}"
        return None

    def cycle_timing(self, overrun: bool) -> str | None:
        """A cycle ended; `overrun`: its work ended after the next deadline. A stop after `overrun_limit`."""
        self.overruns_in_a_row = self.overruns_in_a_row + 1 if overrun else 0
        if self.overruns_in_a_row >= self.config.overrun_limit:
            return (f"{self.overruns_in_a_row} cycle overruns in a row "
                    f"(period {self.config.period_ns / 1e6:.2f} ms)")
        return None

    def tracking(self, setpoints: Readings, readings: Readings) -> tuple[float, str | None]:
        """The worst |set-point − reading| (mm), and a stop reason when it exceeds the bound."""
        error = np.abs(setpoints - readings)
        worst = float(error.max())
        if worst > self.config.tracking_error_mm:
            leg = int(np.argmax(error)) + 1
            return worst, f"tracking error {worst:.2f} mm on leg {leg} exceeds {self.config.tracking_error_mm} mm"
        return worst, None

    def health_due(self, cycle: int) -> bool:
        """Whether node health is checked on this cycle (every `health_every` cycles)."""
        return cycle % self.config.health_every == 0

    def enabled(self) -> None:
        """The platform is taken over: start-up transients of the IDLE cycles do not count."""
        self.overruns_in_a_row = 0

    def reset(self) -> None:
        """A latched fault was cleared."""
        self.stale_in_a_row = 0
