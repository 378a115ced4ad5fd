"""The outside rig's plant: six hydraulic legs that follow their drives' targets, on the true geometry.

Each leg's sensor reading (mm) follows its target as a first-order lag of `bandwidth_hz`, its speed limited to
`max_speed_mm_s`, integrated in steps of at most 1 ms whenever someone looks (a SYNC, a set-point, a probe): no
thread. A target of None is a closed valve (fail-safe): the leg stays where it is. The pose is the true geometry's
forward kinematics of the readings, and the tooling balls follow it into the CMM frame.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from numpy.typing import NDArray

from kinematics import Geometry, forward_kinematics, readings_from_poses, transform_points

STEP_S = 0.001


class Plant:
    """Six legs on `truth`, starting at its home readings; see the module docstring."""

    def __init__(self, truth: Geometry, cmm_frame: tuple[float, ...], bandwidth_hz: float = 15.0,
                 max_speed_mm_s: float = 1000.0) -> None:
        self.truth = truth
        self.cmm_frame = np.asarray(cmm_frame, dtype=np.float64)
        self._tau = 1.0 / (2.0 * math.pi * bandwidth_hz)
        self._max_speed = max_speed_mm_s
        self._lock = threading.Lock()
        self._readings = readings_from_poses(truth, truth.home)[0].copy()
        self._targets: list[float | None] = [None] * 6
        self._t = time.monotonic()
        self._pose = np.array(truth.home, dtype=np.float64)

    def _advance_locked(self, now: float) -> None:
        while self._t < now:
            dt = min(STEP_S, now - self._t)
            for leg, target in enumerate(self._targets):
                if target is not None:
                    step = (target - self._readings[leg]) * (1.0 - math.exp(-dt / self._tau))
                    limit = self._max_speed * dt
                    self._readings[leg] += max(-limit, min(limit, step))
            self._t += dt

    def readings(self) -> NDArray[np.float64]:
        """The six true sensor readings now (mm)."""
        with self._lock:
            self._advance_locked(time.monotonic())
            return self._readings.copy()

    def set_target(self, leg: int, target_mm: float | None) -> None:
        """Leg `leg` (0-based) goes to `target_mm` from now on; None: its valve closes, it stays where it is."""
        with self._lock:
            self._advance_locked(time.monotonic())
            self._targets[leg] = target_mm

    def pose(self) -> NDArray[np.float64]:
        """The platform's true pose now (mm, rad) in the base frame."""
        readings = self.readings()
        self._pose = forward_kinematics(self.truth, readings, self._pose)
        return self._pose.copy()

    def balls_cmm(self) -> NDArray[np.float64]:
        """The centres (8, 3) of every tooling ball now, base balls first, in the CMM frame (mm)."""
        platform = transform_points(self.pose(), self.truth.balls_platform)
        both = np.vstack([self.truth.balls_base, platform])
        return transform_points(self.cmm_frame, both)
