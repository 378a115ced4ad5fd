"""Cycle timing: absolute deadlines that never drift, and resynchronisation after a stall."""

from __future__ import annotations

import time

import pytest

from hil.timing import CycleTimer


def test_deadlines_are_absolute_and_never_start_early() -> None:
    timer = CycleTimer(1000.0)
    ticks = [timer.wait() for _ in range(200)]
    first = ticks[0].deadline_ns - ticks[0].index * timer.period_ns
    for tick in ticks:
        assert tick.deadline_ns == first + tick.index * timer.period_ns  # on the grid: no drift
        assert tick.lateness_ns >= 0
    indices = [t.index for t in ticks]
    assert indices == sorted(set(indices)) and indices[-1] == 200 + timer.skipped


def test_a_stall_skips_missed_deadlines_instead_of_bunching() -> None:
    timer = CycleTimer(500.0)
    timer.wait()
    time.sleep(0.05)  # 25 periods
    tick = timer.wait()
    assert timer.skipped >= 20
    assert tick.lateness_ns < timer.period_ns


def test_rate_out_of_range_is_refused() -> None:
    with pytest.raises(ValueError, match="outside"):
        CycleTimer(5000.0)
