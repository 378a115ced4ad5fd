"""`EncoderBank`: the six encoder TPDOs on the host, their freshness and the stale-reading errors.

Each encoder's TPDO is decoded by the codec its device file gave (`drivers.canopen.pdo_layout.EncoderCodec`: one
precompiled struct, a position slot and scale, optional counter-status and speed slots). What *fresh* means
depends on the layout (docs/can-protocol.md, "Bringing your own devices"):
- with a measurement counter (our 0x2101): the counter advanced and the alarm bit is clear;
- without one, on SYNC: the TPDO arrived after the SYNC; asynchronous: it is younger than its event timer
  (`grace_ns`); and, for both, it is plausible: a position that stays bit-for-bit unchanged while the
  set-point moved more than `frozen_mm` since it last changed, or while the mapped speed says the leg moves
  faster than `frozen_speed_mm_s`, is a frozen measuring chain, not a fresh reading.
Readings are mm (sensor readings, not leg lengths); timestamps are `time.monotonic_ns()` at reception. Plain
lists and one condition: the hot path (one TPDO, benchmarks/bench_can.py `pdo_decode`) stays out of numpy.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.can.network import Network
from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import ASYNC_TYPES, EncoderCodec
from drivers.canopen.rig import Rig, default_rig
from drivers.errors import ProtocolError, StaleReadingError

Readings = NDArray[np.float64]  # (6,) sensor readings, mm

NEVER = -(2**62)  # time.monotonic_ns() of "not yet"
FROZEN_MM = 0.5  # set-point travel (mm) under which an unchanged reading is still plausible
FROZEN_SPEED_MM_S = 5.0  # mapped speed above which an unchanged position is implausible
_ALARM, _COUNTER, _FROZEN, _SPEEDING = 1, 2, 3, 4  # why the last frame was not fresh


@dataclass(frozen=True)
class LegReadings:
    """A snapshot of the six encoders: readings (6,) mm, reception times (6,) ns, ages (6,) s, status bytes."""

    readings_mm: Readings
    timestamps_ns: NDArray[np.int64]
    age_s: NDArray[np.float64]
    status: tuple[int, ...]


class EncoderBank:
    """The latest reading of each encoder, subscribed on `network`; see the module docstring."""

    def __init__(self, network: Network, encoder_ids: Sequence[int], codecs: Sequence[EncoderCodec] | None = None,
                 grace_ns: Sequence[int] | None = None, frozen_mm: float = FROZEN_MM,
                 frozen_speed_mm_s: float = FROZEN_SPEED_MM_S, buses: Sequence[str] | None = None) -> None:
        codecs = default_rig().codecs if codecs is None else codecs  # default: our layout, from drivers/canopen/eds/
        self.encoder_ids = tuple(encoder_ids)
        self._cond = threading.Condition()
        self._values = [math.nan] * cp.LEGS
        self._status = [0] * cp.LEGS
        self._rx_ns = [NEVER] * cp.LEGS
        self._fresh_ns = [NEVER] * cp.LEGS  # reception time + grace of the last fresh reading
        self._grace = list(grace_ns or [0] * cp.LEGS)
        self._counter = [-1] * cp.LEGS
        self._raw: list[int | None] = [None] * cp.LEGS  # last raw position (layouts without a counter)
        self._why = [0] * cp.LEGS
        self._setpoint = [math.nan] * cp.LEGS
        self._moved_from = [math.nan] * cp.LEGS  # set-point when the raw position last changed
        self.frozen_mm, self.frozen_speed_mm_s = frozen_mm, frozen_speed_mm_s
        self.codecs = tuple(codecs)
        self.buses = tuple(buses or ())  # each leg's bus, when the rig runs over several: stale errors name it
        # per COB-ID, all the hot path needs in one lookup
        self._fast = {c.tpdo.cob_id: (leg, c.tpdo.size, c.frame.unpack, c.position, c.counts_per_mm, c.status,
                                      c.speed, c.mm_s_per_count) for leg, c in enumerate(self.codecs)}
        self._plausibility = any(not c.has_counter for c in self.codecs)  # needs the set-points
        self._wait_since: int | None = None
        self._leg = {c.tpdo.cob_id: i for i, c in enumerate(self.codecs)}
        for can_id in self._leg:
            network.subscribe(can_id, self._on_encoder)

    def _on_encoder(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg, size, unpack, pos, per_mm, status_slot, speed_slot, speed_scale = self._fast[can_id]
        if len(data) != size:
            raise ProtocolError(f"encoder of leg {leg + 1} sent {len(data)} bytes, its TPDO"
                                f"{self.codecs[leg].tpdo.number} has {size}; check its PDO mapping (0x1A00-) "
                                "against its device file in the rig file")
        fields = unpack(data)
        with self._cond:
            self._values[leg] = fields[pos] / per_mm
            self._rx_ns[leg] = now
            if status_slot is not None:
                status = fields[status_slot]
                self._status[leg] = status
                counter = status & cp.ENC_COUNTER_MASK
                if not status & cp.ENC_ALARM and counter != self._counter[leg]:
                    self._fresh_ns[leg] = now + self._grace[leg]
                else:
                    self._why[leg] = _ALARM if status & cp.ENC_ALARM else _COUNTER
                self._counter[leg] = counter
            else:
                self._plausible_locked(leg, fields[pos], None if speed_slot is None
                                       else fields[speed_slot] * speed_scale, now)
            since = self._wait_since
            if since is not None and min(self._fresh_ns) >= since:
                self._cond.notify_all()

    def _plausible_locked(self, leg: int, raw: int, speed: float | None, now: int) -> None:
        """No counter: fresh by arrival, unless the position stays unchanged where it cannot."""
        if raw != self._raw[leg]:
            self._raw[leg] = raw
            self._moved_from[leg] = self._setpoint[leg]
        elif abs(self._setpoint[leg] - self._moved_from[leg]) > self.frozen_mm:
            self._why[leg] = _FROZEN
            return
        elif speed is not None and abs(speed) > self.frozen_speed_mm_s:
            self._why[leg] = _SPEEDING
            return
        self._fresh_ns[leg] = now + self._grace[leg]

    def note_setpoints(self, setpoints_mm: ArrayLike) -> None:
        """The set-points just sent (mm): the plausibility check of layouts without a counter compares with them."""
        if not self._plausibility:  # every layout has a counter: nothing to compare
            return
        values = [float(v) for v in np.asarray(setpoints_mm, dtype=np.float64)]
        with self._cond:
            self._setpoint = values
            moved = self._moved_from
            for i, v in enumerate(moved):
                if v != v:  # nan: no reference yet
                    moved[i] = values[i]

    def latest(self, max_age_s: float | None = None) -> LegReadings:
        """The latest readings (6,) mm with reception times and ages; StaleReadingError if older than max_age_s."""
        with self._cond:
            snap = self._snapshot_locked(time.monotonic_ns())
        if max_age_s is not None:
            old = [i for i in range(cp.LEGS) if not snap.age_s[i] <= max_age_s]
            if old:
                raise StaleReadingError(tuple(i + 1 for i in old), tuple(float(snap.age_s[i]) for i in old),
                                        f"allowed age {max_age_s * 1e3:.1f} ms",
                                        all_ages_s=tuple(float(a) for a in snap.age_s))
        return snap

    def wait_fresh(self, since_ns: int, timeout_s: float) -> LegReadings:
        """Wait until all six encoders sent a fresh reading at or after `since_ns`; StaleReadingError on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._wait_since = since_ns
            try:
                while min(self._fresh_ns) < since_ns:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise self._stale_error_locked(since_ns)
                    self._cond.wait(remaining)
            finally:
                self._wait_since = None
            return self._snapshot_locked(time.monotonic_ns())

    def _snapshot_locked(self, now: int) -> LegReadings:
        # Python lists first, then one array each: 9 µs, not 14 with array arithmetic on six values (under the lock)
        stamps = [NEVER if t == NEVER else t - g for t, g in zip(self._fresh_ns, self._grace, strict=True)]
        ages = [math.inf if t == NEVER else (now - t) / 1e9 for t in stamps]
        return LegReadings(np.array(self._values), np.array(stamps, dtype=np.int64), np.array(ages),
                           tuple(self._status))

    def _stale_error_locked(self, since_ns: int) -> StaleReadingError:
        now = time.monotonic_ns()
        all_ages = tuple(math.inf if t == NEVER else (now - t + g) / 1e9
                         for t, g in zip(self._fresh_ns, self._grace, strict=True))
        legs, why = [], []
        for i in range(cp.LEGS):
            if self._fresh_ns[i] >= since_ns:
                continue
            legs.append(i + 1)
            if self._rx_ns[i] + self._grace[i] >= since_ns:
                why.append(f"leg {i + 1}: frames arrive but {self._reason_locked(i)}")
        lines, silent = self._buses_of(legs)
        return StaleReadingError(tuple(legs), tuple(all_ages[leg - 1] for leg in legs), "; ".join(why + lines),
                                 all_ages_s=all_ages, silent_buses=silent)

    def _buses_of(self, legs: Sequence[int]) -> tuple[list[str], tuple[str, ...]]:
        """Which buses the stale `legs` (1-based) are on, when there are several, one line each (a bus whose
        every encoder is stale is named as such: its adapter, cable or termination); and those buses, when
        they are all the stale legs."""
        out, whole = [], []
        for bus in dict.fromkeys(self.buses[leg - 1] for leg in legs) if self.buses else ():
            on = [k + 1 for k, b in enumerate(self.buses) if b == bus]
            stale = [leg for leg in legs if leg in on]
            which = f"leg{'s' * (len(stale) > 1)} {', '.join(str(leg) for leg in stale)}"
            if stale == on:
                whole.append(bus)
                out.append(f"every encoder of bus {bus} ({which}) is stale: check bus {bus}, its adapter, cable and "
                           "termination")
            else:
                out.append(f"{which} on bus {bus}")
        return out, tuple(whole) if len(whole) == len(out) else ()

    def _reason_locked(self, leg: int) -> str:
        why = self._why[leg]
        if why == _ALARM:
            return "alarm bit set"
        if why == _FROZEN:
            return (f"the reading stays unchanged while the set-point moved "
                    f"{abs(self._setpoint[leg] - self._moved_from[leg]):.2f} mm (frozen measuring chain)")
        if why == _SPEEDING:
            return "the position stays unchanged while its speed says the leg moves (frozen measuring chain)"
        return "measurement counter frozen"


def fresh_graces(rig: Rig) -> list[int]:
    """Per encoder, how long (ns) a reading stays fresh beyond the SYNC: its event timer if asynchronous, else 0."""
    out = []
    for node in rig.encoders:
        assert node.codec is not None
        tpdo = node.codec.tpdo
        ttype = tpdo.transmission_type if node.transmission_type is None else node.transmission_type
        timer = tpdo.event_timer_ms if node.event_timer_ms is None else node.event_timer_ms
        out.append(timer * 1_000_000 if ttype in ASYNC_TYPES else 0)
    return out
