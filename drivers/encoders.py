"""`EncoderBank`: the six encoder TPDOs on the host, their freshness and the stale-reading errors.

A reading is *fresh* when its measurement counter advanced and its alarm bit is clear, so a frozen encoder
(same frame repeated) shows as a stale reading just like a silent one. Readings are mm (sensor readings, not
leg lengths); timestamps are `time.monotonic_ns()` at reception. Plain lists and one condition: the hot path
(one TPDO, ~1.3 µs, benchmarks/bench_can.py `pdo_decode`) stays out of numpy.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers import can_protocol as cp
from drivers.errors import ProtocolError, StaleReadingError
from drivers.network import Network

Readings = NDArray[np.float64]  # (6,) sensor readings, mm

_ENC = struct.Struct("<iB")
NEVER = -(2**62)  # time.monotonic_ns() of "not yet"


@dataclass(frozen=True)
class LegReadings:
    """A snapshot of the six encoders: readings (6,) mm, reception times (6,) ns, ages (6,) s, status bytes."""

    readings_mm: Readings
    timestamps_ns: NDArray[np.int64]
    age_s: NDArray[np.float64]
    status: tuple[int, ...]


class EncoderBank:
    """The latest reading of each encoder, subscribed on `network`; see the module docstring."""

    def __init__(self, network: Network, encoder_ids: Sequence[int]) -> None:
        self._cond = threading.Condition()
        self._values = [math.nan] * cp.LEGS
        self._status = [0] * cp.LEGS
        self._rx_ns = [NEVER] * cp.LEGS
        self._fresh_ns = [NEVER] * cp.LEGS
        self._counter = [-1] * cp.LEGS
        self._wait_since: int | None = None
        self._leg = {cp.TPDO1_BASE + nid: i for i, nid in enumerate(encoder_ids)}
        for can_id in self._leg:
            network.subscribe(can_id, self._on_encoder)

    def _on_encoder(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._leg[can_id]
        if len(data) != 5:
            raise ProtocolError(f"encoder of leg {leg + 1} sent {len(data)} bytes, the TPDO has 5; "
                                "check its PDO mapping (0x1A00) against drivers/eds/leg_encoder.eds")
        counts, status = _ENC.unpack(data)
        with self._cond:
            self._values[leg] = counts / cp.COUNTS_PER_MM
            self._status[leg] = status
            self._rx_ns[leg] = now
            counter = status & cp.ENC_COUNTER_MASK
            if not status & cp.ENC_ALARM and counter != self._counter[leg]:
                self._fresh_ns[leg] = now
            self._counter[leg] = counter
            since = self._wait_since
            if since is not None and min(self._fresh_ns) >= since:
                self._cond.notify_all()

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
        stamps = np.array(self._fresh_ns, dtype=np.int64)
        ages = np.where(stamps == NEVER, np.inf, (now - stamps) / 1e9)
        return LegReadings(np.array(self._values), stamps, ages, tuple(self._status))

    def _stale_error_locked(self, since_ns: int) -> StaleReadingError:
        now = time.monotonic_ns()
        all_ages = tuple(math.inf if t == NEVER else (now - t) / 1e9 for t in self._fresh_ns)
        legs, why = [], []
        for i in range(cp.LEGS):
            if self._fresh_ns[i] >= since_ns:
                continue
            legs.append(i + 1)
            if self._rx_ns[i] >= since_ns:
                reason = "alarm bit set" if self._status[i] & cp.ENC_ALARM else "measurement counter frozen"
                why.append(f"leg {i + 1}: frames arrive but {reason}")
        return StaleReadingError(tuple(legs), tuple(all_ages[leg - 1] for leg in legs), "; ".join(why),
                                 all_ages_s=all_ages)
