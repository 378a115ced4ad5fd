"""A Stewart platform's geometry: six legs, stroke, workspace, tooling balls and tolerances (mm, rad), and the
covariance of its calibrated parameters when a calibration made it.

Reading and writing the geometry file is `kinematics.geometry_file`, which also checks the mechanism.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from configs import DEFAULT_GEOMETRY, shipped_path

LEG_COUNT = 6
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Tolerance:
    """1-sigma manufacturing tolerances used as calibration priors: joint and offset in mm, scale dimensionless."""

    joint: float = 1.0
    offset: float = 1.0
    scale: float = 0.001


@dataclass(frozen=True, eq=False)
class ParameterCovariance:
    """Covariance (n, n) of the named free parameters (mm², mm, dimensionless²), of calibration `model`."""

    model: str  # "42", "48" or the comma-separated names the calibration was asked for
    names: tuple[str, ...]  # stable parameter names such as leg3.base.x, PARAMETER_NAMES order
    matrix: NDArray[np.float64]
    noise_scale: float | None = None  # σ_true / σ_stated of the pose noise the covariance was computed with

    def __post_init__(self) -> None:
        matrix = np.array(self.matrix, dtype=np.float64)
        if matrix.shape != (len(self.names), len(self.names)):
            raise ValueError(f"a covariance of {len(self.names)} parameters is {len(self.names)}×{len(self.names)}, "
                             f"got shape {matrix.shape}")
        matrix.setflags(write=False)
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def sigma(self) -> NDArray[np.float64]:
        """±1σ per parameter (n,), mm or dimensionless."""
        return np.sqrt(np.maximum(np.diag(self.matrix), 0.0))


@dataclass(frozen=True, eq=False)
class Geometry:
    """A Stewart platform: joint centres, leg offsets and scales, stroke, workspace (mm, rad), tooling balls,
    and optionally the covariance of its calibrated parameters."""

    name: str
    base: FloatArray  # (6, 3) b_i, base frame, mm
    platform: FloatArray  # (6, 3) a_i, platform frame, mm
    offset: FloatArray  # (6,) l0_i, mm
    scale: FloatArray  # (6,) k_i
    stroke: FloatArray  # (6, 2) allowed readings, mm
    workspace_min: FloatArray  # (6,) mm, rad
    workspace_max: FloatArray  # (6,) mm, rad
    home: FloatArray  # (6,) mm, rad
    balls_platform: FloatArray  # (M, 3) platform frame, mm
    balls_base: FloatArray  # (K, 3) base frame, mm
    tolerance: Tolerance = field(default_factory=Tolerance)
    covariance: ParameterCovariance | None = None  # of the calibrated parameters, when a calibration made it

    def __post_init__(self) -> None:
        for name in ("base", "platform", "offset", "scale", "stroke", "workspace_min", "workspace_max", "home",
                     "balls_platform", "balls_base"):
            value = np.array(getattr(self, name), dtype=np.float64)
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def same_as(self, other: Geometry, atol: float = 0.0) -> bool:
        """True when every array of both geometries agrees within `atol`."""
        return all(
            np.allclose(getattr(self, k), getattr(other, k), rtol=0.0, atol=atol)
            for k in ("base", "platform", "offset", "scale", "stroke", "workspace_min", "workspace_max", "home",
                      "balls_platform", "balls_base")
        ) and self.tolerance == other.tolerance


def default_geometry_path() -> Path:
    """The shipped geometry, configs/default.toml (package data)."""
    return shipped_path(DEFAULT_GEOMETRY)
