"""Point-to-point moves in pose space with per-axis and per-leg velocity and acceleration limits.

A move is a straight line from the start pose to the target, timed by one trapezoidal profile of the path
parameter s ∈ [0, 1], so all six axes start and arrive together. The profile is slowed until the legs, whose
readings are checked by IK along the whole path, respect their own velocity and acceleration limits and stay
inside the stroke. A target outside the workspace or a path outside the stroke raises LimitError before
anything is sent.

A move in progress can be braked (`PoseMove.braking(t)`): from its path parameter and rate at t it decelerates
at the move's own path acceleration to rest on the same straight path, and stays there. The profile's limits
hold for every rate up to its cruise rate and every path acceleration up to its own, so the brake keeps the
axes and legs within their velocity and acceleration limits too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from kinematics import Geometry, LimitError, Pose, inverse_kinematics, pose_to_display

Vector6 = NDArray[np.float64]  # (6,)


def _vector6(values: tuple[float, ...]) -> Vector6:
    return np.array(values, dtype=np.float64)


@dataclass(frozen=True)
class MotionLimits:
    """Per-axis limits (mm/s, rad/s; mm/s², rad/s²), per-leg limits (mm/s, mm/s²) and the stroke margin (mm)."""

    velocity: Vector6 = field(default_factory=lambda: _vector6((600, 600, 600, *[math.radians(60)] * 3)))
    acceleration: Vector6 = field(default_factory=lambda: _vector6((5000, 5000, 5000, *[math.radians(400)] * 3)))
    leg_velocity: float = 450.0
    leg_acceleration: float = 6000.0
    stroke_margin: float = 2.0


MAX_PATH_RATE = 500.0  # 1/s: the whole path in no less than ~4 ms


class PoseMove:
    """A timed straight-line move; `pose_at(t)` gives the set-point pose t seconds after its start."""

    def __init__(self, start: Pose, target: Pose, s_velocity: float, s_acceleration: float) -> None:
        self.start = np.array(start, dtype=np.float64)
        self.target = np.array(target, dtype=np.float64)
        self.delta = self.target - self.start
        self.v = s_velocity
        self.a = s_acceleration
        if not np.any(self.delta):
            self.t_ramp = self.t_cruise = 0.0
        else:
            self.t_ramp = min(self.v / self.a, math.sqrt(1.0 / self.a))
            self.v = self.a * self.t_ramp
            self.t_cruise = max(0.0, (1.0 - self.a * self.t_ramp**2) / self.v)
        self.duration = 2 * self.t_ramp + self.t_cruise

    def progress(self, t: float) -> float:
        """Path parameter s ∈ [0, 1] at t seconds."""
        if t <= 0.0 or self.duration == 0.0:
            return 0.0 if self.duration and t <= 0.0 else 1.0
        if t >= self.duration:
            return 1.0
        if t < self.t_ramp:
            return 0.5 * self.a * t * t
        ramp = 0.5 * self.a * self.t_ramp**2
        if t < self.t_ramp + self.t_cruise:
            return ramp + self.v * (t - self.t_ramp)
        left = self.duration - t
        return 1.0 - 0.5 * self.a * left * left

    def rate(self, t: float) -> float:
        """Path rate ds/dt (1/s) at t seconds; 0 before the start and after the end."""
        if t <= 0.0 or t >= self.duration:
            return 0.0
        if t < self.t_ramp:
            return self.a * t
        if t < self.t_ramp + self.t_cruise:
            return self.v
        return self.a * (self.duration - t)

    def pose_at(self, t: float) -> Pose:
        """Set-point pose (mm, rad) t seconds after the start of the move."""
        return self.start + self.progress(t) * self.delta

    def braking(self, t: float) -> BrakingMove:
        """This move braked from t seconds after its start: to rest on its path at its path acceleration."""
        return BrakingMove(self, t)


class BrakingMove(PoseMove):
    """A move brought to rest on its path: `pose_at(t)` is t seconds after the brake began.

    At t = 0 the pose and the path rate are the braked move's at the time it was braked; the rate then falls at
    the move's path acceleration `a` to 0 at `duration`, at `stop`, where the brake stays. `target` is still the
    braked move's target (where a re-plan from the stop goes) and `original` the move itself.
    """

    def __init__(self, move: PoseMove, t: float) -> None:
        self.original: PoseMove = move.original if isinstance(move, BrakingMove) else move
        self.start, self.target, self.delta = move.start, move.target, move.delta
        self.v, self.a = move.v, move.a
        self.s0 = move.progress(t)  # where the brake begins on the path ...
        self.rate0 = move.rate(t)  # ... and at what rate (1/s)
        self.t_ramp, self.t_cruise = self.rate0 / self.a, 0.0  # a deceleration ramp only
        self.duration = self.t_ramp
        self.s_stop = min(1.0, self.s0 + 0.5 * self.rate0 * self.duration)  # s0 + ṡ0²/(2a), never past the end
        self.stop = self.start + self.s_stop * self.delta

    def progress(self, t: float) -> float:
        """Path parameter s at t seconds after the brake began: s0 + ṡ0·t − a·t²/2 until the stop."""
        if t <= 0.0:
            return self.s0
        if t >= self.duration:
            return self.s_stop
        return min(self.s_stop, self.s0 + t * (self.rate0 - 0.5 * self.a * t))

    def rate(self, t: float) -> float:
        """Path rate ds/dt (1/s) at t seconds after the brake began; 0 from the stop on."""
        if t >= self.duration:
            return 0.0
        return self.rate0 - self.a * max(t, 0.0)


def check_target(geometry: Geometry, target: Pose) -> None:
    """Raise LimitError unless the pose lies in the workspace box (the box is convex, so the path does too)."""
    if not np.all(np.isfinite(target)):
        raise LimitError(f"target {target.tolist()} is not finite; refused, nothing sent")
    inside = (geometry.workspace_min - 1e-9 <= target) & (target <= geometry.workspace_max + 1e-9)  # mm, rad
    if not inside.all():
        outside = [(axis, value) for axis, value, ok in
                   zip(("x", "y", "z", "roll", "pitch", "yaw"), pose_to_display(target), inside, strict=True) if not ok]
        text = ", ".join(f"{axis} = {value:.3f}" for axis, value in outside)
        raise LimitError(f"target outside the workspace of '{geometry.name}' ({text}); refused, nothing sent. "
                         "Fix: keep targets within [workspace] min/max of the geometry file")


def plan_move(geometry: Geometry, start: Pose, target: Pose, limits: MotionLimits, samples: int = 64) -> PoseMove:
    """A move from start to target within every limit; LimitError if the target or path is unreachable."""
    target = np.asarray(target, dtype=np.float64)
    check_target(geometry, target)
    delta = target - np.asarray(start, dtype=np.float64)
    if not np.any(delta):
        return PoseMove(start, target, 1.0, 1.0)
    s = np.linspace(0.0, 1.0, samples + 1)
    ik = inverse_kinematics(geometry, np.asarray(start) + s[:, None] * delta)
    lo = geometry.stroke[:, 0] + limits.stroke_margin
    hi = geometry.stroke[:, 1] - limits.stroke_margin
    bad = (ik.readings < lo) | (ik.readings > hi)
    if bad.any():
        k, leg = np.argwhere(bad)[0]
        raise LimitError(f"the move to {pose_to_display(target).round(3).tolist()} (mm, deg) takes leg {leg + 1} to "
                         f"{ik.readings[k, leg]:.2f} mm, outside its stroke [{lo[leg]:g}, {hi[leg]:g}] (with margin); "
                         "refused, nothing sent")
    # Path-parameter rates, capped so that a vanishing move still takes a few ms and stays finite.
    span = np.maximum(np.abs(delta), 1e-12)
    v = min(float(np.min(limits.velocity / span)), MAX_PATH_RATE)
    a = min(float(np.min(limits.acceleration / span)), MAX_PATH_RATE**2)
    ds = 1.0 / samples
    first = np.abs(np.diff(ik.readings, axis=0)).max() / ds  # max |dℓ/ds|
    second = np.abs(np.diff(ik.readings, 2, axis=0)).max() / ds**2 if samples > 1 else 0.0
    safety = 0.95
    if first > 0:
        v = min(v, safety * limits.leg_velocity / first)
    # |ℓ''|·ṡ² + |ℓ'|·s̈ ≤ leg_acceleration, with ṡ ≤ v and s̈ ≤ a
    while second * v * v + first * a > safety * limits.leg_acceleration:
        if second * v * v > 0.5 * safety * limits.leg_acceleration:
            v *= 0.9
        else:
            a *= 0.9
    return PoseMove(start, target, v, a)
