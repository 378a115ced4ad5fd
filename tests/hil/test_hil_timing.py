"""Cycle timing: absolute deadlines that never drift, and resynchronisation after a stall."""

from __future__ import annotations

import pytest

from hil.loop.timing import CycleTimer


def test_deadlines_are_absolute_and_never_start_early() -> None:
    timer = CycleTimer(1000.0)
    ticks = [timer.wait() for _ in range(200)]
    first = ticks[0].deadline_ns - ticks[0].index * timer.period_ns
    for tick in ticks:
        assert tick.deadline_ns == first + tick.index * timer.period_ns  # on the grid: no drift
        assert tick.lateness_ns >= 0
    indices = [t.index for t in ticks]
    assert indices == sorted(set(indices)) and indices[-1] == 200 + timer.skipped


class FakeClock:
    """A clock that advances 1 µs per reading and by the whole amount on sleep: time the test decides."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        self.now_ns += 1_000
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += round(seconds * 1e9)


def test_a_stall_skips_missed_deadlines_instead_of_bunching() -> None:
    clock = FakeClock()
    timer = CycleTimer(500.0, clock=clock, sleep=clock.sleep)
    first = timer.wait()
    assert first.index == 1 and first.deadline_ns == 2_000_000 + 1_000  # the grid starts at the first reading
    clock.sleep(0.05)  # a stall of 25 periods while cycle 1 runs
    tick = timer.wait()
    assert timer.skipped == 24  # deadlines 2..25 passed during the stall: skipped, not run back to back
    assert tick.index == 26 and tick.deadline_ns == first.deadline_ns + 25 * timer.period_ns
    assert 0 <= tick.lateness_ns < timer.period_ns  # back on the grid at the first deadline after the stall
    following = timer.wait()
    assert following.index == 27 and following.deadline_ns == tick.deadline_ns + timer.period_ns


def test_a_sleep_that_overshoots_whole_periods_skips_them_too() -> None:
    clock = FakeClock()
    oversleep = [0]

    def sleep(seconds: float) -> None:  # the process was not woken for 30 ms more than asked
        clock.sleep(seconds)
        clock.now_ns += oversleep.pop() if oversleep else 0

    timer = CycleTimer(500.0, clock=clock, sleep=sleep)
    first = timer.wait()
    oversleep.append(30_000_000)
    tick = timer.wait()
    assert timer.skipped == 14 and tick.index == first.index + 15  # woke 29.7 ms after its deadline: on the grid
    assert tick.deadline_ns == first.deadline_ns + 15 * timer.period_ns  # after the stall, not before it
    assert 0 <= tick.lateness_ns < timer.period_ns


def test_rate_out_of_range_is_refused() -> None:
    with pytest.raises(ValueError, match="outside"):
        CycleTimer(5000.0)
