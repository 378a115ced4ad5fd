"""The supervisor: decides, cycle by cycle, what is a device fault and what is a host-timing event.

Device faults end in a latched controlled stop: EMCY, a lost heartbeat, one encoder stale or in alarm while the
others are fresh, tracking error, FK failure, a limit. Host-timing events do not: a late cycle (`late_fraction` of a
period or more behind, skipped deadlines included), a stall (`stall_periods` periods or more behind, or as many
cycles with no reading from any of the six encoders while the loop is on time, for up to `all_stale_timeout_s`), and
all six readings late together within `stall_recovery_cycles` after a late cycle. So are heartbeats late while no
node is heard (one node's loss while others beat stays a device fault), and six silent encoders or twelve silent
heartbeats become a device fault after `all_stale_timeout_s` (the bus, the adapter or the supply); on a rig of
several buses, so do every encoder or every heartbeat of one bus, late together. They are counted,
a stall's length is logged, and the controller rides them through. The budget stops it: stalls that held it up for
more than `max_stalled_fraction` of the last minute, more than `max_stalls_per_min` stalls in it, or one stall that
lasts `max_stall_s`.

It holds no thread, sends nothing and never stops the platform itself: each check returns the reason for a
controlled stop, or None. The controller (hil.loop.cycle) acts on it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import HeartbeatLost, StaleReadingError
from hil.loop.states import ControllerConfig, Readings

LEGS = 6
MINUTE_NS = 60_000_000_000


@dataclass
class Stall:
    """One host stall: when it began (cycle time, ns), how far behind the loop fell (ns, summed), the deadlines
    it missed, and the cycles with no reading from any encoder while the loop was on time."""

    start_ns: int
    behind_ns: int = 0
    missed: int = 0
    readings_cycles: int = 0
    ended: bool = False

    def length_ns(self, period_ns: int) -> int:
        """How long the stall held the platform up (ns)."""
        return self.behind_ns + self.readings_cycles * period_ns


class Supervisor:
    """Fault decisions and host-stall bookkeeping (see the module docstring)."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        self.stale_in_a_row = 0
        self.all_stale_in_a_row = 0  # cycles without any of the six readings while the loop was on time
        self.overruns_in_a_row = 0
        self.stalls = 0  # host stalls ridden through since start
        self.longest_stall_ns = 0
        self.host_stale_cycles = 0  # cycles whose six readings were all late right after a late cycle
        self.stall: Stall | None = None  # the stall in progress, or the last one
        self.stalled_now = False  # a stall goes on in this cycle
        self.loop_stalled_now = False  # ... and the loop itself was held up (no set-point could be sent)
        self._recover_until = 0  # cycle number up to which late readings count as the host's
        self._health_cycle = 0  # the last cycle whose heartbeats were checked
        self._grace_s = 0.0  # the last stall's length: no node could be heard meanwhile
        self._grace_until: float = 0  # cycle up to which heartbeats get that much longer
        self._cycle = 0
        self._all_silent_since: int | None = None  # since when every node's heartbeat has been late (ns)
        self._recent: deque[Stall] = deque()  # the stalls that began in the last minute, the one going on too
        self._recent_ended_ns = 0  # how long the ended ones of them held the platform up (ns, summed)

    # --- host timing -----------------------------------------------------------------------------------

    def timing(self, cycle: int, behind_ns: int, now_ns: int) -> str | None:
        """This cycle started `behind_ns` after its due time; a stop reason if that breaks the stall budget."""
        config = self.config
        if behind_ns >= config.late_fraction * config.period_ns:
            self._recover_until = cycle + config.stall_recovery_cycles
        if behind_ns >= config.stall_periods * config.period_ns:
            return self._stalled(now_ns, behind_ns=behind_ns)
        return None

    def _stalled(self, now_ns: int, behind_ns: int = 0, readings: bool = False) -> str | None:
        """A stall begins or goes on in this cycle; a stop reason if it breaks the budget."""
        config, period = self.config, self.config.period_ns
        self.stalled_now = True
        self.loop_stalled_now = self.loop_stalled_now or behind_ns > 0
        stall, began = self.stall, False
        if stall is None or stall.ended:
            stall, began = Stall(now_ns), True
            self.stall = stall
            self.stalls += 1
            self._recent.append(stall)
            while self._recent[0].start_ns <= now_ns - MINUTE_NS:
                self._recent_ended_ns -= self._recent.popleft().length_ns(period)
        stall.behind_ns += behind_ns
        stall.missed += behind_ns // period
        stall.readings_cycles += readings
        reason = self._over_budget(stall, began)
        if reason is None and now_ns - stall.start_ns > config.max_stall_s * 1e9:
            reason = self._host_message(f"the control loop has been held up for "
                                        f"{(now_ns - stall.start_ns) / 1e9:.1f} s without a break")
        return reason

    def end_cycle(self) -> Stall | None:
        """At the end of every cycle: the stall that ended (no stall went on in this cycle), or None."""
        config = self.config
        self._cycle += 1
        stalled, self.stalled_now, self.loop_stalled_now = self.stalled_now, False, False
        stall = self.stall
        if stalled or stall is None or stall.ended:
            return None
        stall.ended = True
        length_ns = stall.length_ns(config.period_ns)
        self._recent_ended_ns += length_ns
        self.longest_stall_ns = max(self.longest_stall_ns, length_ns)
        self._grace_s = length_ns / 1e9
        grace_cycles = config.heartbeat_timeout_s * config.rate_hz  # infinite with heartbeat checks off
        self._grace_until = self._cycle + round(grace_cycles) if math.isfinite(grace_cycles) else math.inf
        return stall

    def recovering(self, cycle: int) -> bool:
        """Whether `cycle` is within `stall_recovery_cycles` of a late cycle (or in one)."""
        return cycle <= self._recover_until

    def _over_budget(self, stall: Stall, began: bool) -> str | None:
        """Whether the stalls of the last minute, `stall` (going on) included, break the budget: their share
        of the minute on every stalled cycle, their number when one begins."""
        config, count, length_ns = self.config, len(self._recent), stall.length_ns(self.config.period_ns)
        held_s = (self._recent_ended_ns + length_ns) / 1e9
        longest_ms = max(self.longest_stall_ns, length_ns) / 1e6
        if held_s > config.max_stalled_fraction * MINUTE_NS / 1e9:
            return self._host_message(f"stalls held the control loop up for {held_s:.1f} s of the last minute "
                                      f"(budget {config.max_stalled_fraction * 100:g} % of it; {count} stalls, the "
                                      f"longest {longest_ms:.1f} ms)")
        if began and count > config.max_stalls_per_min:
            return self._host_message(f"{count} stalls of the control loop in the last minute (budget "
                                      f"{config.max_stalls_per_min}; {held_s:.1f} s held up, the longest "
                                      f"{longest_ms:.1f} ms)")
        return None

    def _host_message(self, what: str) -> str:
        return (f"host timing: {what}: this machine could not hold {self.config.rate_hz:g} Hz. Try a lower "
                "--rate, real-time priority (--realtime, as root or with CAP_SYS_NICE), or fewer other loads on "
                "this machine; then --resume")

    # --- readings --------------------------------------------------------------------------------------

    def fresh(self) -> None:
        """All six readings of the last SYNC arrived."""
        self.stale_in_a_row = 0
        self.all_stale_in_a_row = 0

    def stale(self, error: StaleReadingError, cycle: int, now_ns: int,
              silent: tuple[int, ...] = (1, 2, 3, 4, 5, 6)) -> tuple[str | None, bool]:
        """No fresh readings this cycle: (a stop reason or None, whether it is the host's timing).

        All six late right after a late cycle: the host's, ridden through. All six late while the loop is on
        time: a stall of the link (the simulator, the adapter, the receive thread), ridden through for up to
        `all_stale_timeout_s`, then a device fault. On a rig of several buses, every encoder of a bus late
        together (and no other) is that bus's link, as all six are the one bus's. Any other stale set: after
        `stale_cycles` in a row, a fault if one of `silent` (the legs that answered none of the last
        `stale_cycles` SYNCs) is among them; legs that answer, only late, leave those cycles without a complete
        set and no more.
        """
        config = self.config
        if len(error.legs) == LEGS or error.silent_buses:
            which = ("all six encoders" if len(error.legs) == LEGS else
                     f"every encoder of bus {', '.join(error.silent_buses)}")
            if self.recovering(cycle):
                self.host_stale_cycles += 1  # neither counted nor forgiven
                return None, False
            self.all_stale_in_a_row += 1
            count, first = self.all_stale_in_a_row, round(config.stall_periods)
            if count >= config.all_stale_timeout_s * config.rate_hz:
                return (f"stale encoder data from {which} for {count} cycles while the loop was on "
                        f"time: the bus, the adapter or the encoders' supply: {error}"), False
            if count < first:  # late readings, as any bus has now and then: not yet a stall
                return None, False
            reason = self._stalled(now_ns, readings=True)
            if count == first and self.stall is not None:
                self.stall.readings_cycles += first - 1  # the cycles before it became a stall
            return reason, reason is not None
        self.stale_in_a_row += 1
        if self.stale_in_a_row >= config.stale_cycles and set(silent) & set(error.legs):
            return f"stale encoder data for {self.stale_in_a_row} cycles: {error}", False
        return None, False

    def cycle_timing(self, overrun: bool) -> None:
        """A cycle ended; `overrun`: its work ended after the next deadline (counted and logged, ridden)."""
        self.overruns_in_a_row = self.overruns_in_a_row + 1 if overrun else 0

    def tracking(self, setpoints: Readings, readings: Readings) -> tuple[float, str | None]:
        """The worst |set-point − reading| (mm), and a stop reason when it exceeds the bound."""
        error = np.abs(setpoints - readings)
        worst = float(error.max())
        if worst > self.config.tracking_error_mm:
            leg = int(np.argmax(error)) + 1
            return worst, f"tracking error {worst:.2f} mm on leg {leg} exceeds {self.config.tracking_error_mm} mm"
        return worst, None

    def heartbeat_limit(self, cycle: int) -> float | None:
        """On every `health_every`-th cycle, the heartbeat age (s) to check node health with; None otherwise.

        Right after a late cycle the receive thread is still catching up with the heartbeats that came
        meanwhile: their age is not checked (EMCY, drive faults and bus errors are), unless it went unchecked
        for twice the recovery window (a heartbeat loss is then found at most that much later). For one
        heartbeat timeout after a stall, the limit is longer by the stall: no node could be heard during it.
        """
        config = self.config
        if cycle % config.health_every:
            return None
        if self.recovering(cycle) and cycle - self._health_cycle < 2 * config.stall_recovery_cycles:
            return math.inf
        self._health_cycle = cycle
        grace = self._grace_s if self._cycle <= self._grace_until else 0.0
        return config.heartbeat_timeout_s + grace

    def heartbeats_late(self, late: Sequence[HeartbeatLost], nodes: Sequence[Any], limit_s: float,
                        now_ns: int) -> str | None:
        """Heartbeats older than `limit_s` (`late`, one error per node): a device fault if another node of its bus
        was heard after one of them was due (that node is lost while the link works), else None for up to
        `all_stale_timeout_s` (a silence of the link or the host; nodes beat out of phase, so in a silence
        some fall late before others). A rig of several buses: each bus's link on its own."""
        ages = {node.node_id: node.heartbeat_age_s for node in nodes}
        bus = {node.node_id: getattr(node, "bus", "") for node in nodes}  # "" on a rig of one bus
        newest: dict[str, float] = {}
        for node in nodes:
            newest[bus[node.node_id]] = min(newest.get(bus[node.node_id], math.inf), node.heartbeat_age_s)
        for error in late:  # heard after it was due: another node of its bus (the link works)
            if newest[bus[error.node_id]] < ages[error.node_id] - limit_s:
                self._all_silent_since = None
                return str(error)
        if self._all_silent_since is None:
            self._all_silent_since = now_ns
        silent_s = (now_ns - self._all_silent_since) / 1e9
        if silent_s >= self.config.all_stale_timeout_s:
            silent = sorted({bus[error.node_id] for error in late})
            count = sum(bus[nid] in silent for nid in ages)
            of = f" of bus {', '.join(silent)}" if silent != [""] else ""
            return (f"no heartbeat from any of the {count} nodes{of} for {silent_s:.2f} s, since the first was "
                    f"more than {limit_s} s old: the bus, the adapter or the nodes' supply ({late[0]})")
        return None

    def heartbeats_fresh(self) -> None:
        """A health check passed."""
        self._all_silent_since = None

    def enabled(self) -> None:
        """The platform is taken over."""
        self.overruns_in_a_row = 0

    def reset(self) -> None:
        """A latched fault was cleared."""
        self.stale_in_a_row = 0
