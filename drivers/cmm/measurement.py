"""What a CMM measurement returns, whichever instrument took it: ball centres by id, and for a probing CMM the
probed points and the sphere fits behind them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.cmm.sphere_fit import SphereFit

Point = NDArray[np.float64]  # (3,) mm


@dataclass(frozen=True)
class ProbeRecord:
    """One PtMeas: ball id, nominal surface point and normal (CMM frame, mm), the reported tip centre (None
    when it failed), tip radius (mm), monotonic ns when it was answered, outcome ("ok" or the error number)."""

    ball: str
    nominal: Point
    normal: Point
    point: Point | None
    tip_radius_mm: float
    t_ns: int
    outcome: str = "ok"


@dataclass(frozen=True)
class CMMMeasurement:
    """One measurement: balls by id (3,) mm CMM frame, their status, missing ids, monotonic ns start/end."""

    seq: int
    balls: dict[str, Point]
    status: dict[str, str]
    missing: tuple[str, ...]
    started_ns: int
    finished_ns: int
    rejected_lines: int = 0
    extra: dict[str, str] = field(default_factory=dict)
    fits: dict[str, SphereFit] = field(default_factory=dict)  # probing CMMs: the sphere fit of each ball
    probes: tuple[ProbeRecord, ...] = ()  # probing CMMs: every PtMeas of this measurement

    def platform_balls(self) -> dict[str, Point]:
        """The measured platform balls (ids P1..), mm, CMM frame."""
        return {k: v for k, v in self.balls.items() if k.startswith("P")}

    def base_balls(self) -> dict[str, Point]:
        """The measured base balls (ids B1..), mm, CMM frame."""
        return {k: v for k, v in self.balls.items() if k.startswith("B")}

    def centre_sigma_mm(self, ids: list[str] | None = None) -> float | None:
        """The rms 1-sigma per coordinate of the fitted centres (of `ids`), mm; None without fits."""
        sigmas = [fit.sigma for k, fit in self.fits.items() if ids is None or k in ids]
        return float(np.sqrt(np.mean(np.square(sigmas)))) if sigmas else None

    @property
    def duration_s(self) -> float:
        """Time from trigger to END line, s."""
        return (self.finished_ns - self.started_ns) / 1e9
