"""The simulated hexapod: hidden true geometry, hydraulic leg dynamics, encoder model and CMM frame.

- True geometry = nominal + uniform errors within the geometry's tolerances (seeded), incl. scale errors.
- Each leg is a rate-limited second-order servo on its own sensor reading (bandwidth ~15 Hz, damping 0.8,
  speed limit), with end stops at the stroke limits; a disabled leg is hydraulically locked.
- Encoders add Gaussian noise and quantise to the protocol resolution (0.1 µm).
- The CMM frame is a fixed rigid transform of the base frame, unknown to the controller (seeded).
- The true pose is `kinematics.forward_kinematics` on the true geometry and the true (noise-free) readings.

Time is `time.monotonic_ns()`; the plant integrates lazily up to the time it is asked about (`advance`).
Not thread safe on its own: the node emulation calls it under its lock.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

import kinematics
from drivers.canopen import protocol as cp

FloatArray = NDArray[np.float64]
Rotation = NDArray[np.float64]  # (3, 3)
Point = NDArray[np.float64]  # (3,) mm


@dataclass(frozen=True)
class PlantConfig:
    """Plant parameters: servo bandwidth (Hz), damping, speed limit (mm/s), noises (mm), CMM time (s)."""

    bandwidth_hz: float = 15.0
    damping: float = 0.8
    max_speed_mm_s: float = 600.0  # hydraulic legs of this size move 0.5–1 m/s
    step_s: float = 0.0005
    encoder_noise_mm: float = 0.0005
    cmm_noise_mm: float = 0.005
    cmm_time_s: float = 0.3
    cmm_shift_mm: float = 2000.0  # scale of the CMM frame's translation from the base frame
    cmm_tilt_rad: float = math.radians(2.0)  # scale of its roll/pitch; yaw is arbitrary


def draw_true_geometry(nominal: kinematics.Geometry, rng: np.random.Generator) -> kinematics.Geometry:
    """Nominal geometry with uniform errors within ±tolerance on joints (mm), offsets (mm) and scales."""
    tol = nominal.tolerance
    return dataclasses.replace(
        nominal,
        name=f"{nominal.name}-true",
        base=nominal.base + rng.uniform(-tol.joint, tol.joint, nominal.base.shape),
        platform=nominal.platform + rng.uniform(-tol.joint, tol.joint, nominal.platform.shape),
        offset=nominal.offset + rng.uniform(-tol.offset, tol.offset, nominal.offset.shape),
        scale=nominal.scale + rng.uniform(-tol.scale, tol.scale, nominal.scale.shape),
    )


def draw_cmm_frame(rng: np.random.Generator, config: PlantConfig) -> tuple[Rotation, Point]:
    """(R, t) with p_cmm = R·p_base + t: an arbitrary yaw, small roll/pitch, a shift of ~cmm_shift_mm."""
    rpy = np.array([rng.uniform(-1, 1) * config.cmm_tilt_rad, rng.uniform(-1, 1) * config.cmm_tilt_rad,
                    rng.uniform(-math.pi, math.pi)])
    shift = rng.uniform(-1, 1, 3) * config.cmm_shift_mm * np.array([1.0, 1.0, 0.25])
    return kinematics.rotation_matrix(rpy), shift


class Plant:
    """Six hydraulic legs on the true geometry; positions are true sensor readings in mm."""

    def __init__(self, nominal: kinematics.Geometry, seed: int = 0, config: PlantConfig | None = None,
                 now_ns: int = 0) -> None:
        self.config = config or PlantConfig()
        self.nominal = nominal
        self.rng = np.random.default_rng(seed)
        self.true_geometry = draw_true_geometry(nominal, self.rng)
        self.cmm_rotation, self.cmm_translation = draw_cmm_frame(self.rng, self.config)
        home = kinematics.readings_from_poses(self.true_geometry, self.true_geometry.home)[0]
        self.position = [float(v) for v in home]
        self.velocity = [0.0] * cp.LEGS
        self.target = list(self.position)
        self.servo_on = [False] * cp.LEGS
        self.stuck = [False] * cp.LEGS
        self.stroke = [(float(a), float(b)) for a, b in self.true_geometry.stroke]
        self.t_ns = now_ns
        self._pose_guess = np.array(self.true_geometry.home, dtype=np.float64)
        self._wn = 2 * math.pi * self.config.bandwidth_hz

    def clamp_to_stroke(self, leg: int, reading_mm: float) -> tuple[float, bool]:
        """(reading clamped to the stroke of `leg`, whether it was clamped)."""
        lo, hi = self.stroke[leg]
        value = min(max(reading_mm, lo), hi)
        return value, value != reading_mm

    def settled(self) -> bool:
        """True when no leg moves or has anywhere to go."""
        return all(v == 0.0 for v in self.velocity) and all(
            not on or stuck or t == x
            for on, stuck, t, x in zip(self.servo_on, self.stuck, self.target, self.position, strict=True))

    def advance(self, now_ns: int) -> float:
        """Integrate the leg dynamics up to `now_ns`; returns the elapsed time in s."""
        dt = (now_ns - self.t_ns) / 1e9
        if dt <= 0:
            return 0.0
        self.t_ns = now_ns
        if self.settled():
            return dt
        steps = max(1, math.ceil(dt / self.config.step_s))
        steps = min(steps, 20_000)
        h = dt / steps
        wn, zeta, vmax = self._wn, self.config.damping, self.config.max_speed_mm_s
        k1, k2 = wn * wn * h, 2.0 * zeta * wn * h
        for i in range(cp.LEGS):
            x, v = self.position[i], self.velocity[i]
            if self.stuck[i] or not self.servo_on[i]:
                self.velocity[i] = 0.0  # stuck, or valve closed: hydraulically locked
                continue
            target = self.target[i]
            lo, hi = self.stroke[i]
            for _ in range(steps):
                v += k1 * (target - x) - k2 * v
                v = vmax if v > vmax else (-vmax if v < -vmax else v)
                x += v * h
                if x < lo:
                    x, v = lo, 0.0
                elif x > hi:
                    x, v = hi, 0.0
            if abs(target - x) < 1e-9 and abs(v) < 1e-9:
                x, v = target, 0.0
            self.position[i], self.velocity[i] = x, v
        return dt

    def encoder_reading(self, leg: int) -> float:
        """What the encoder of `leg` measures now: true reading + noise, quantised to 0.1 µm (mm)."""
        noisy = self.position[leg] + self.rng.normal(0.0, self.config.encoder_noise_mm)
        return round(noisy * cp.COUNTS_PER_MM) / cp.COUNTS_PER_MM

    def true_readings(self) -> FloatArray:
        """The true sensor readings (6,) mm (no noise)."""
        return np.array(self.position)

    def true_pose(self) -> FloatArray:
        """The platform's true pose (6,) mm, rad: FK on the true geometry and the true readings."""
        pose = kinematics.forward_kinematics(self.true_geometry, self.true_readings(), self._pose_guess)
        self._pose_guess = pose
        return pose

    def to_cmm(self, points_base: FloatArray) -> FloatArray:
        """Points (M, 3) from the base frame to the CMM frame, mm."""
        return np.asarray(points_base) @ self.cmm_rotation.T + self.cmm_translation

    def ball_coordinates(self, noise: bool = True) -> dict[str, Point]:
        """Tooling balls P1.. (platform) and B1.. (base) in the CMM frame, mm, with CMM noise if `noise`."""
        g = self.true_geometry
        platform = self.to_cmm(kinematics.transform_points(self.true_pose(), g.balls_platform))
        base = self.to_cmm(g.balls_base)
        sigma = self.config.cmm_noise_mm if noise else 0.0
        out: dict[str, Point] = {}
        for prefix, points in (("P", platform), ("B", base)):
            for k, p in enumerate(points):
                out[f"{prefix}{k + 1}"] = p + self.rng.normal(0.0, sigma, 3) if sigma else p.copy()
        return out
