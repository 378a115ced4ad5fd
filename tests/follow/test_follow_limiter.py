"""The streamed set-point (hil.loop.streaming): limits, refusals, the watchdog and prediction, cycle by cycle."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from hil.loop import MotionLimits, StreamFollower, StreamSample
from kinematics import Geometry, load_geometry, readings_for_pose
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
HOME = np.array(GEOMETRY.home, dtype=np.float64)
LIMITS = MotionLimits()
PERIOD_NS = 2_000_000
DT = PERIOD_NS / 1e9


class Source:
    """A sample source the test sets by hand."""

    def __init__(self) -> None:
        self.sample: StreamSample | None = None
        self.sequence = 0

    def send(self, pose: NDArray[np.float64], now_ns: int) -> None:
        self.sequence += 1
        self.sample = StreamSample(self.sequence, now_ns / 1e9, np.array(pose, dtype=np.float64), now_ns)

    def newest(self) -> StreamSample | None:
        return self.sample


def follower(source: Source, geometry: Geometry = GEOMETRY, timeout_s: float = 0.05,
             predict_s: float = 0.0) -> StreamFollower:
    out = StreamFollower(geometry, LIMITS, source, 500.0, timeout_s, predict_s)
    out.start(HOME, 0)
    return out


def run(f: StreamFollower, source: Source, poses: list[NDArray[np.float64] | None], first: int = 1
        ) -> NDArray[np.float64]:
    """Step the follower once per 2 ms cycle, sending each pose (None: send nothing); the set-points (N, 6)."""
    out = []
    for k, pose in enumerate(poses, start=first):
        if pose is not None:
            source.send(pose, k * PERIOD_NS)
        out.append(f.step(k * PERIOD_NS).setpoint)
    return np.array(out)


def assert_within_limits(setpoints: NDArray[np.float64], start: NDArray[np.float64]) -> None:
    """Every axis and every leg within its velocity and acceleration limits (a small discretisation margin)."""
    poses = np.vstack([start, start, setpoints])  # at rest before the first
    velocity = np.diff(poses, axis=0) / DT
    acceleration = np.diff(velocity, axis=0) / DT
    assert np.all(np.abs(velocity) <= LIMITS.velocity * 1.001 + 1e-9)
    assert np.all(np.abs(acceleration) <= LIMITS.acceleration * 1.001 + 1e-6)
    legs = np.array([readings_for_pose(GEOMETRY, p)[0] for p in poses])
    leg_velocity = np.diff(legs, axis=0) / DT
    assert np.abs(leg_velocity).max() <= LIMITS.leg_velocity
    assert np.abs(np.diff(leg_velocity, axis=0)).max() / DT <= LIMITS.leg_acceleration


def test_a_jump_is_never_followed_raw_but_reached_within_every_limit() -> None:
    source = Source()
    f = follower(source)
    target = HOME + np.array([60.0, -40.0, 30.0, math.radians(3), 0, math.radians(-2)])
    setpoints = run(f, source, [target] * 500)
    assert np.abs(setpoints[0] - HOME).max() < 0.05  # the first cycle barely moves
    assert_within_limits(setpoints, HOME)
    np.testing.assert_allclose(setpoints[-1], target, atol=1e-9)  # and it gets there, at rest
    assert f.stats.followed == 500 and f.stats.outside == 0


def test_a_steady_sine_is_followed_exactly_after_the_start() -> None:
    source = Source()
    f = follower(source)
    t = np.arange(1, 1001) * DT
    wave = np.sin(np.pi * t)[:, None] * np.array([20.0, 0, 20.0, math.radians(1), 0, 0])
    setpoints = run(f, source, list(HOME + wave))
    assert_within_limits(setpoints, HOME)
    assert np.abs(setpoints[100:] - (HOME + wave)[100:]).max() < 1e-9
    assert np.abs(setpoints[:20] - (HOME + wave)[:20]).max() > 0.1  # the start of the sine is a velocity step


def test_a_sample_outside_the_workspace_is_refused_counted_and_the_last_reachable_pose_held() -> None:
    source = Source()
    f = follower(source)
    reachable = HOME + np.array([10.0, 0, 0, 0, 0, 0])
    run(f, source, [reachable] * 200)
    outside = HOME + np.array([500.0, 0, 0, 0, 0, 0])
    setpoints = run(f, source, [outside] * 10, first=201)
    assert f.stats.outside == 10 and f.stats.followed == 200
    assert "workspace" in f.last_refused
    np.testing.assert_allclose(setpoints, np.tile(reachable, (10, 1)), atol=1e-12)


def test_a_sample_outside_the_stroke_is_refused_too() -> None:
    home_legs = readings_for_pose(GEOMETRY, HOME)[0]
    stroke = GEOMETRY.stroke.copy()
    stroke[:, 1] = home_legs + 10.0 + LIMITS.stroke_margin  # 10 mm of stroke left above home
    short = dataclasses.replace(GEOMETRY, stroke=stroke)
    source = Source()
    f = follower(source, short)
    setpoints = run(f, source, [HOME + np.array([0, 0, 30.0, 0, 0, 0])] * 50)
    assert f.stats.outside == 50 and "stroke" in f.last_refused
    np.testing.assert_allclose(setpoints, np.tile(HOME, (50, 1)))


RAMP = [HOME + np.array([0.1 * k, 0.0, 0.05 * k, 0, 0, 0]) for k in range(1, 301)]  # 50 and 25 mm/s


def test_the_watchdog_holds_at_rest_and_following_resumes_from_there_through_the_limits() -> None:
    source = Source()
    f = follower(source, timeout_s=0.05)
    moving = run(f, source, RAMP)
    stopped = run(f, source, [None] * 100, first=301)  # the stream stops
    assert f.mode == "HELD" and f.stats.stream_losses == 1
    assert_within_limits(np.vstack([moving, stopped]), HOME)
    np.testing.assert_allclose(stopped[-30:], np.tile(stopped[-1], (30, 1)))  # at rest
    stopping_mm = 50.0**2 / (2 * LIMITS.acceleration[0])  # from 50 mm/s at the axis' deceleration
    assert np.abs(stopped[-1] - RAMP[-1]).max() <= stopping_mm  # near the last sample, never far past it
    before = stopped[-1].copy()
    resumed = run(f, source, [HOME] * 400, first=401)  # fresh samples, far away: from the held pose, limited
    assert f.mode == "FOLLOWING"
    assert_within_limits(np.vstack([moving, stopped, resumed]), HOME)
    assert np.abs(resumed[0] - before).max() < 0.05
    np.testing.assert_allclose(resumed[-1], HOME, atol=1e-9)


def test_a_watchdog_brake_while_moving_stays_on_the_path() -> None:
    source = Source()
    f = follower(source, timeout_s=0.003)  # shorter than the stop: the brake begins while moving
    moving = run(f, source, RAMP)
    stopped = run(f, source, [None] * 50, first=301)
    assert f.mode == "HELD" and f.stats.stream_losses == 1
    assert_within_limits(np.vstack([moving, stopped]), HOME)
    start, velocity = stopped[0], (stopped[0] - np.vstack([moving, stopped])[-51]) / DT  # as the brake began
    braked = stopped[1:] - start
    assert braked[-1, 0] > 0.05 and np.all(braked[:, [1, 3, 4, 5]] == 0)
    np.testing.assert_allclose(braked[:, 0] * velocity[2], braked[:, 2] * velocity[0], atol=1e-9)  # a straight line


def test_prediction_extrapolates_by_the_sample_age_and_no_further_than_its_bound() -> None:
    source = Source()
    f = follower(source, predict_s=0.004)
    velocity = np.array([50.0, 0, 0, 0, 0, 0])  # mm/s
    for k in range(1, 200):  # a sample every cycle, 1 ms old when the cycle reads it
        now = k * PERIOD_NS
        pose = HOME + velocity * (now / 1e9)
        source.sample = StreamSample(k, now / 1e9, pose, now - 1_000_000)
        step = f.step(now)
    assert step.target is not None
    np.testing.assert_allclose(step.target, pose + velocity * 0.001, atol=1e-9)
    now = 200 * PERIOD_NS
    pose = HOME + velocity * (now / 1e9)
    source.sample = StreamSample(200, now / 1e9, pose, now - 30_000_000)  # 30 ms old when read
    step = f.step(now)
    assert step.target is not None
    np.testing.assert_allclose(step.target, pose + velocity * 0.004, atol=1e-9)  # no further than the bound


def test_a_finish_brakes_and_takes_no_more_samples() -> None:
    source = Source()
    f = follower(source)
    run(f, source, [HOME + np.array([0.1 * k, 0, 0, 0, 0, 0]) for k in range(1, 101)])
    f.finish()
    held = run(f, source, [HOME + np.array([100.0, 0, 0, 0, 0, 0])] * 100, first=101)
    assert f.at_rest and f.stats.followed == 100 and f.stats.stream_losses == 0
    assert held[-1][0] < 11.0  # it stopped near where it was, not at the new sample


def test_prediction_counts_the_age_on_the_senders_clock_so_arrival_jitter_does_not_shake_it() -> None:
    source = Source()
    f = follower(source, predict_s=0.01)
    velocity = np.array([50.0, 0, 0, 0, 0, 0])
    rng = np.random.default_rng(3)
    targets = []
    for k in range(1, 400):
        now = k * PERIOD_NS
        sender_s = (k - 1) * DT  # the sender's clock runs 2 ms behind this one, less the delay
        delay_ns = 300_000 + int(rng.uniform(0, 900_000))  # 0.3 to 1.2 ms on the way
        if k % 7:  # and every seventh sample comes late, with the next one
            source.sample = StreamSample(k, sender_s, HOME + velocity * sender_s, now - PERIOD_NS + delay_ns)
        targets.append(f.step(now).target)
    # after the least delay has been seen, every target is the stream at (cycle time - clock offset - least delay)
    late = np.array([t for t in targets[200:] if t is not None])
    times = (np.arange(201, 400) * PERIOD_NS - PERIOD_NS + 300_000) / 1e9 - DT  # on the sender's clock, roughly
    assert len(late) == len(times)
    spread = late[:, 0] - (HOME[0] + velocity[0] * times)
    assert np.ptp(spread) < 0.005  # mm: the same offset every cycle (the least delay seen, 0.3 ms and a bit)
