"""How much slower this machine runs than the host that started it, and the test bounds that follow from it.

Off the guest the factor is 1 and nothing changes; in the emulated socketcan guest (tests/vcan_guest.py) the
controller's rate, bounds and speeds are scaled by it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.loop.states import ControllerConfig

ENV_INSIDE = "STEWART_VCAN_GUEST"  # "1" inside the guest: use vcan0 directly
ENV_HOST_WORKLOAD = "STEWART_HOST_WORKLOAD_S"  # the host's time for `workload_seconds()`
ENV_FACTOR = "STEWART_TIMING_FACTOR"  # guest slowdown against the host (1 where not emulated)


def inside_guest() -> bool:
    """True in the guest this module booted."""
    return os.environ.get(ENV_INSIDE) == "1"


def timing_factor() -> float:
    """How many times slower this machine runs Python than the host that started it (1.0 off the guest)."""
    try:
        return max(1.0, float(os.environ.get(ENV_FACTOR, "1")))
    except ValueError:
        return 1.0


GUEST_LATE_S_PER_FACTOR = 0.08  # the simulator's late answers in the guest: this many s per unit of timing factor
# The emulation's own pauses: stalls held a guest loop up for 6.1 s of a minute (23 stalls) at factor 11.
GUEST_MAX_STALLED_FRACTION = 0.5


def scaled_s(seconds: float) -> float:
    """A wall-clock bound of a test, for this machine: `seconds` times the timing factor."""
    return seconds * timing_factor()


def scaled_config(config: ControllerConfig) -> ControllerConfig:
    """`config` for this machine: unchanged off the guest; in it, the rate divided by twice the timing factor (not
    below 10 Hz: the controller and the simulator share the guest's two CPUs), every bound in seconds that many
    times longer, and moves at 1/sqrt(factor) of the speed (`guest_speed()`): the simulator answers late by the same
    factor, and the distance a leg covers meanwhile is what the tracking bound sees. That bound grows by the
    distance a leg at that speed covers in two of the longer periods (the readings it compares with are a period
    old, the drives answer a period later) and in the simulator's occasional late answers under emulation (~0.6 s at
    factor 18 and ~1.0 s at factor 19 were seen; two of six legs 0.5 s late at factor 11). So k (`stale_cycles`)
    covers those late answers too, and the stall budget allows `GUEST_MAX_STALLED_FRACTION` of a minute."""
    factor = timing_factor()
    if factor <= 1.0:
        return config
    rate_hz = max(10.0, config.rate_hz / (2 * factor))
    slowed = config.slowed(factor).at_speed(guest_speed())
    late_s = 2 * (1.0 / rate_hz - config.period_s) + GUEST_LATE_S_PER_FACTOR * factor
    lag_mm = slowed.limits.leg_velocity * late_s
    stale_cycles = max(config.stale_cycles, math.ceil(GUEST_LATE_S_PER_FACTOR * factor * rate_hz))
    return dataclasses.replace(slowed, rate_hz=rate_hz, tracking_error_mm=config.tracking_error_mm + lag_mm,
                               stale_cycles=stale_cycles,
                               max_stalled_fraction=max(config.max_stalled_fraction, GUEST_MAX_STALLED_FRACTION))


def guest_speed() -> float:
    """The fraction of the motion limits that moves run at here: 1 off the guest, 1/sqrt(timing factor) in it."""
    return 1.0 / timing_factor() ** 0.5


def workload_seconds(repeats: int = 3) -> float:
    """Best of `repeats` times of a fixed pure-Python workload (dicts, floats, calls), seconds."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        table: dict[int, float] = {}
        acc = 0.0
        for i in range(200_000):
            table[i & 1023] = acc
            acc += (i % 7) * 0.5 - table.get((i * 31) & 1023, 0.0) * 1e-6
        best = min(best, time.perf_counter() - start)
    return best


def busy_cores(interval_s: float = 0.5) -> float | None:
    """How many CPUs this machine's processes kept busy over `interval_s` (user, nice, system, irq; not the
    hypervisor's steal), from /proc/stat; None where there is none. Called while this process sleeps, it is the
    load of the others."""

    def sample() -> tuple[int, int]:
        with open("/proc/stat") as stat:
            fields = [int(v) for v in stat.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
        return fields[0] + fields[1] + fields[2] + fields[5] + fields[6], sum(fields)

    try:
        busy0, total0 = sample()
        time.sleep(interval_s)
        busy1, total1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    cpus = os.cpu_count() or 1
    return cpus * (busy1 - busy0) / max(1, total1 - total0)
