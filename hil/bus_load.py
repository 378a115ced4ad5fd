"""The bus budget of a run: each bus's computed load, checked before anything moves, and its measured load
logged on /can/bus_load once a second.

`planned_loads` computes the load of each bus of the rig at the loop rate (drivers.canopen.bus_load: the frames
the devices send after the start-up, worst-case stuffing); `check_budget` refuses a rate that puts a bus over
the budget. `BusLoadMeter` is a frame tap of the leg network (on its receive thread and under its send lock,
never on the loop's): it adds each frame's worst-case bits to its bus's counter, and its own thread logs the
last second's figures. A frame goes to the bus of its CAN id (a node's PDOs, heartbeat, SDO and EMCY: the
node's bus); SYNC, NMT, the controller's heartbeat and ids of no node of the rig count on every bus (they go
out on each; with one transport for all, that is exact for one bus). With one transport per bus, `tap_for(bus)`
is the tap of that bus's network (`attach` chooses).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivers.canopen import BusBudgetError, BusLoad, check_budget, describe_loads, rig_bus_loads
from drivers.canopen import protocol as cp
from drivers.canopen.rig import Rig, default_rig, frame_routes, load_rig
from hil.log import format as fmt
from hil.session import CONTROLLER_HEARTBEAT_S

logger = logging.getLogger(__name__)
PERIOD_S = 1.0


def planned_loads(rig_path: str | Path | None, rate_hz: float, can_bitrate: int | None = None,
                  ) -> tuple[Rig, tuple[BusLoad, ...]]:
    """The rig (None: our own legs) and each bus's load at `rate_hz`; `can_bitrate` is the bit rate of a
    one-bus rig whose file gives none (the command line's)."""
    rig = load_rig(rig_path) if rig_path else default_rig()
    bitrates = {}
    if can_bitrate and len(rig.buses) == 1 and rig.buses[0].bitrate is None:
        bitrates = {rig.buses[0].name: int(can_bitrate)}
    return rig, rig_bus_loads(rig, rate_hz, round(CONTROLLER_HEARTBEAT_S * 1000), bitrates)


def checked_loads(rig_path: str | Path | None, rate_hz: float, budget_pct: float,
                  can_bitrate: int | None = None, channels: int = 1) -> tuple[Rig, tuple[BusLoad, ...]]:
    """`planned_loads`, and BusBudgetError (one line, the fixes) if a bus is over `budget_pct`; a rig of more buses
    than the run has CAN channels is checked as one bus too (they share the wire)."""
    rig, loads = planned_loads(rig_path, rate_hz, can_bitrate)
    check_budget(loads, budget_pct, rig)
    check_shared(rig, rate_hz, budget_pct, channels, can_bitrate)
    return rig, loads


def announce_and_check(rig_path: str | Path | None, rate_hz: float, budget_pct: float, can_bitrate: int | None,
                       say: Any = print, channels: int | None = 1) -> None:
    """At a run's start: each bus's planned load, one line each through `say`, then BusBudgetError if a bus (or
    the `channels` CAN channels they share; None: one per bus, as the simulator serves them) is over
    `budget_pct`, before the simulator or any bus opens."""
    rig, loads = planned_loads(rig_path, rate_hz, can_bitrate)
    for line in describe_loads(loads, rig):
        say(line)
    check_budget(loads, budget_pct, rig)
    check_shared(rig, rate_hz, budget_pct, len(rig.buses) if channels is None else channels, can_bitrate)


def check_shared(rig: Rig, rate_hz: float, budget_pct: float, channels: int, can_bitrate: int | None = None) -> None:
    """BusBudgetError if the rig's buses, all on fewer CAN channels than it names (one: `--can-channel` gives one
    for a rig of several buses), load that one channel over `budget_pct`."""
    if len(rig.buses) <= channels:
        return
    first = rig.buses[0]
    shared = dataclasses.replace(rig, buses=(first,), encoders=tuple(dataclasses.replace(n, bus=first.name)
                                                                     for n in rig.encoders),
                                 drives=tuple(dataclasses.replace(n, bus=first.name) for n in rig.drives))
    bitrates = {first.name: can_bitrate or first.bitrate_bps}
    (load,) = rig_bus_loads(shared, rate_hz, round(CONTROLLER_HEARTBEAT_S * 1000), bitrates)
    if load.percent > budget_pct:
        names = ", ".join(b.name for b in rig.buses)
        raise BusBudgetError(f"the rig's buses {names} share this run's {channels} CAN channel"
                             f"{'s' * (channels > 1)}: {load.percent:.1f} % loaded at {rate_hz:g} Hz (worst-case "
                             f"stuffing), over the {budget_pct:g} % budget. Fix: a lower rate (--rate "
                             f"{int(load.max_rate_hz(budget_pct))} or less), or one CAN channel per bus "
                             f"(--can-channel with {len(rig.buses)} channels, in the rig's bus order)")


class BusLoadMeter:
    """A frame tap that counts each bus's bits (worst-case stuffing), and a thread that logs /can/bus_load."""

    def __init__(self, loads: Sequence[BusLoad], rig: Rig, log: Any = None, period_s: float = PERIOD_S) -> None:
        self.loads = tuple(loads)
        self.log = log
        self.period_s = period_s
        self._route = frame_routes(rig)  # the buses each id goes out on, as the leg network sends; the loads
        # are in the rig's bus order
        self._dlc_bits = [cp.frame_bits(min(n, 8)) for n in range(65)]
        # one writer each: the receive thread counts rx, the senders (under the send lock) tx
        self._rx = [0] * len(self.loads)
        self._tx = [0] * len(self.loads)
        self._start_ns = 0
        self._start_bits = [0] * len(self.loads)
        self.peak_pct = [0.0] * len(self.loads)
        self.published = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stewart-bus-load", daemon=True)

    def frame(self, direction: str, can_id: int, data: bytes, t_ns: int) -> None:
        """The frame tap: one received ("rx") or sent ("tx") frame."""
        counters = self._rx if direction == "rx" else self._tx
        bits = self._dlc_bits[len(data)]
        for k in self._route[can_id & 0x7FF]:
            counters[k] += bits

    def tap_for(self, bus: str) -> Any:
        """A frame tap for a transport that carries only the bus named `bus` (one python-can Bus per bus): every
        frame it sees counts on that bus. Each bus's counters then have one writer per direction, as here."""
        k = [load.bus for load in self.loads].index(bus)
        dlc_bits = self._dlc_bits

        def tap(direction: str, can_id: int, data: bytes, t_ns: int) -> None:
            (self._rx if direction == "rx" else self._tx)[k] += dlc_bits[len(data)]
        return tap

    def attach(self, legs: Any) -> None:
        """Tap the leg network: with one transport per bus, each bus's own tap (`tap_for`); else `frame`, which
        routes each frame to its bus by CAN id."""
        names = tuple(getattr(legs, "names", ()))
        if len(names) > 1 and names == tuple(load.bus for load in self.loads):
            for name in names:
                legs.add_frame_tap(self.tap_for(name), bus=name)
        else:
            legs.add_frame_tap(self.frame)

    def bits(self) -> list[int]:
        """Bits counted per bus so far (both directions)."""
        return [rx + tx for rx, tx in zip(self._rx, self._tx, strict=True)]

    def message(self, measured_pct: Sequence[float]) -> dict[str, Any]:
        """A /can/bus_load payload (stewart.BusLoad)."""
        return {"t_ns": time.monotonic_ns(), "buses": [
            {"bus": load.bus, "computed_pct": round(load.percent, 2), "measured_pct": round(pct, 2)}
            for load, pct in zip(self.loads, measured_pct, strict=True)]}

    def mean_pct(self) -> list[float]:
        """Measured load per bus since the meter started, in %."""
        elapsed = (time.monotonic_ns() - self._start_ns) / 1e9 if self._start_ns else 0.0
        if elapsed <= 0:
            return [0.0] * len(self.loads)
        return [100.0 * (b - b0) / elapsed / load.bitrate
                for b, b0, load in zip(self.bits(), self._start_bits, self.loads, strict=True)]

    def summary(self) -> str:
        """One line: each bus's computed load and its measured one, the mean since the start and the busiest
        window."""
        return "bus load (worst-case stuffing): " + "; ".join(
            f"bus {load.bus} {load.percent:.1f} % computed, {mean:.1f} % measured (peak {peak:.1f} %)"
            for load, mean, peak in zip(self.loads, self.mean_pct(), self.peak_pct, strict=True))

    def __enter__(self) -> BusLoadMeter:
        self._start_ns = time.monotonic_ns()
        self._start_bits = self.bits()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        last_ns, last = time.monotonic_ns(), self.bits()
        stopping = False
        while not stopping:
            stopping = self._stop.wait(self.period_s)
            now_ns, now = time.monotonic_ns(), self.bits()
            elapsed = (now_ns - last_ns) / 1e9
            if stopping and elapsed < 0.5 * self.period_s:
                break  # the last window too short to say much
            pct = [100.0 * (b - b0) / elapsed / load.bitrate for b, b0, load in zip(now, last, self.loads, strict=True)]
            last_ns, last = now_ns, now
            self.peak_pct = [max(p, q) for p, q in zip(self.peak_pct, pct, strict=True)]
            try:
                if self.log is not None:
                    self.log.log(fmt.TOPIC_BUS_LOAD, self.message(pct))
                self.published += 1
            except Exception:  # the figure must never stop the platform
                logger.exception("bus load meter: logging failed")
