"""The mechanics behind the simulated I++ server: a probe tip that moves in straight lines among the tooling
balls (true centres from the plant, CMM frame), touches them along a PtMeas line, and collides with them.

PtMeas(S, n): the tip centre goes straight to S + n·(tip + approach), then along -n until it touches a ball
(|tip centre - ball centre| = ball + tip radius) or has gone `search` past the surface point S. The reported
point is that tip centre (plus the probing noise); ER is the tip radius. Moves that pass through a ball are
collisions (error 2504); a PtMeas that touches nothing is "surface not found" (1006).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Point = NDArray[np.float64]  # (3,) mm
BallSource = Callable[[], dict[str, Point]]  # true ball centres now, CMM frame, mm


@dataclass(frozen=True)
class ProbeConfig:
    """The simulated CMM: ball and tip radius, probing noise (mm, 1 sigma per axis), time per PtMeas (s)."""

    ball_radius_mm: float = 10.0
    tip_radius_mm: float = 1.5
    noise_mm: float = 0.0008  # sub-micrometre, as a good bridge CMM probes
    probe_time_s: float = 0.0
    tools: tuple[str, ...] = ("RefTool", "Probe1")
    homed: bool = True
    volume_mm: float = 10000.0  # the machine's volume: |x|, |y|, |z| up to this in its own frame


def segment_distance(a: Point, b: Point, c: Point) -> float:
    """Shortest distance from point c to the segment a-b, mm."""
    d = b - a
    length2 = float(d @ d)
    t = 0.0 if length2 == 0.0 else min(1.0, max(0.0, float((c - a) @ d) / length2))
    return float(np.linalg.norm(a + t * d - c))


class Machine:
    """Tip position, probing parameters and the physics of GoTo and PtMeas; see the module docstring."""

    def __init__(self, balls: BallSource, config: ProbeConfig, rng: np.random.Generator) -> None:
        self.balls = balls
        self.config = config
        self.rng = rng
        self.position = np.array([0.0, 0.0, config.volume_mm * 0.9])
        self.homed = config.homed
        self.tool = "NoTool"
        self.params = {"Approach": 10.0, "Search": 10.0, "Retract": 2.0, "Speed": 50.0, "Accel": 500.0}

    def inside(self, point: Point) -> bool:
        """True when the point is inside the machine's volume."""
        return bool(np.all(np.abs(point) <= self.config.volume_mm))

    def _reach(self) -> float:
        return self.config.ball_radius_mm + self.config.tip_radius_mm

    def move(self, target: Point) -> str:
        """Move the tip straight to `target`: "" or the error number (1008 outside, 2504 collision)."""
        if not self.inside(target):
            return "1008"
        reach = self._reach()
        for centre in self.balls().values():
            if segment_distance(self.position, target, centre) < reach - 1e-9:
                return "2504"
        self.position = np.array(target, dtype=np.float64)
        return ""

    def probe(self, surface: Point, normal: Point) -> tuple[Point | None, str]:
        """PtMeas: (reported tip centre, "") or (None, error number)."""
        n = normal / np.linalg.norm(normal)
        tip, approach, search = self.config.tip_radius_mm, self.params["Approach"], self.params["Search"]
        start = surface + n * (tip + approach)
        error = self.move(start)
        if error:
            return None, error
        reach = self._reach()
        best: float | None = None  # largest t (first touch) on L(t) = surface + n·(tip + t), t in [-search, approach]
        for centre in self.balls().values():
            w = surface + n * tip - centre
            b = float(w @ n)
            disc = b * b - (float(w @ w) - reach * reach)
            if disc < 0:
                continue
            t = -b + float(np.sqrt(disc))  # the root nearer the start
            if -search <= t <= approach and (best is None or t > best):
                best = t
        if best is None:
            self.position = surface + n * (tip - search)
            self.move(start)  # back out along the same line
            return None, "1006"
        contact = surface + n * (tip + best)
        self.position = contact + n * self.params["Retract"]
        return contact + self.rng.normal(0.0, self.config.noise_mm, 3), ""
