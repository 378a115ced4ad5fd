"""The cycle in its streamed mode, one cycle at a time on the in-process simulator (tests.hil.test_hil_cycle)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from drivers.canopen.legs import LegNetwork
from hil.loop import State, StreamFollower, StreamSample
from hil.session import Endpoints, open_legs
from tests.hil.test_hil_cycle import ALL_LEGS, GEOMETRY, Stepper, enabled
from tests.transports import VirtualRig


@pytest.fixture
def cycle_rig() -> Iterator[tuple[VirtualRig, LegNetwork]]:
    """The in-process simulator (virtual bus) and a leg network on it, opened without a CMM."""
    rig = VirtualRig(channel="follow-cycle-by-cycle")
    try:
        with open_legs(Endpoints.from_json(rig.endpoints)) as (_bus, legs):
            legs.reset_faults()
            yield rig, legs
    finally:
        rig.close()

Feedback = tuple[int, int, object, int, int]


class Source:
    """The newest sample, set by the test."""

    def __init__(self) -> None:
        self.sample: StreamSample | None = None

    def send(self, sequence: int, pose: np.ndarray, now_ns: int) -> None:
        self.sample = StreamSample(sequence, now_ns / 1e9, np.array(pose, dtype=np.float64), now_ns)

    def newest(self) -> StreamSample | None:
        return self.sample


def following(stepper: Stepper) -> tuple[StreamFollower, Source, list[Feedback]]:
    core, source, feedback = stepper.core, Source(), []
    follower = StreamFollower(GEOMETRY, core.config.limits, source, core.config.rate_hz, 0.05, 0.0,
                              lambda *values: feedback.append(values))
    core.attach(follower)
    stepper.step(2)
    core.follow(follower)
    return follower, source, feedback


def test_cycle_by_cycle_a_jump_in_the_stream_is_followed_within_the_leg_rate_with_feedback_every_cycle(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    stepper = enabled(cycle_rig[1])
    core = stepper.core
    follower, source, feedback = following(stepper)
    assert core.state == State.MOVING and core.following
    start, first = core.commanded_pose, len(stepper.setpoints)
    target = start + np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])
    for k in range(300):
        source.send(k, target, stepper.now_ns)
        stepper.step()
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-9)
    times = np.array([t for t, _ in stepper.setpoints[first:]])
    sent = np.array([v for _, v in stepper.setpoints[first:]])
    assert np.abs(sent[0] - stepper.setpoints[first - 1][1]).max() < 0.05  # no jump on the first cycle
    steps = np.abs(np.diff(sent, axis=0)).max(axis=1) / (np.diff(times) / 1e9)
    assert steps.max() <= core.config.limits.leg_velocity
    assert len(feedback) == 302 and [f[3] for f in feedback[:2]] == [1, 1]  # ENABLED, then following
    assert {f[3] for f in feedback[2:]} == {16} and feedback[-1][4] == 299
    assert follower.stats.followed == 300 and len(follower.stats.latency_ns) == 300
    core.stop("test over", fault=False)
    stepper.step()
    assert not core.following and core.state == State.IDLE and feedback[-1][3] == 0


def test_cycle_by_cycle_a_host_stall_while_following_holds_then_follows_again_from_the_held_pose(
        cycle_rig: tuple[VirtualRig, LegNetwork]) -> None:
    rig, legs = cycle_rig
    stepper = enabled(legs)
    core = stepper.core
    _, source, _ = following(stepper)
    start = core.commanded_pose
    for k in range(40):  # a ramp of 20 mm/s in z
        source.send(k, start + np.array([0, 0, 0.04 * k, 0, 0, 0]), stepper.now_ns)
        stepper.step()
    held = stepper.setpoints[-1][1]
    stepper.silence(rig, ALL_LEGS)
    stepper.step(gap_ns=100_000_000)  # the loop wakes 100 ms late
    stepper.silence(rig, ALL_LEGS, on=False)
    assert core.state == State.MOVING and core.stalls == 1
    first = len(stepper.setpoints)
    target = start + np.array([0, 0, 3.0, 0, 0, 0])
    for k in range(40, 440):
        source.send(k, target, stepper.now_ns)
        stepper.step()
    assert core.state == State.MOVING and core.following
    np.testing.assert_allclose(core.commanded_pose, target, atol=1e-9)
    times = np.array([t for t, _ in stepper.setpoints])
    sent = np.array([v for _, v in stepper.setpoints])
    resumed = first + next(j for j, v in enumerate(sent[first:]) if np.abs(v - held).max() > 0)
    assert np.abs(sent[first - 2:resumed] - held).max() == 0  # the drives kept the set-point they held
    assert np.abs(sent[resumed] - held).max() <= core.config.settle_error_mm + 0.05  # from there, limited
    steps = np.abs(np.diff(sent, axis=0)).max(axis=1) / (np.diff(times) / 1e9)
    assert steps.max() <= core.config.limits.leg_velocity * 1.05
