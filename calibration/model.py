"""The identification model: which of the 48 parameters are free, their prior, and their units.

Parameter units: joints and offsets in mm; a scale is dimensionless and is expressed in
"mm-equivalents" (scale × the leg's stroke span: the length error it causes at full stroke) wherever
parameters of both kinds are compared (column scaling, estimation-error rms, study deviations).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from kinematics import (
    PARAMETER_COUNT,
    PARAMETER_NAMES,
    Geometry,
    geometry_from_vector,
    parameter_sigmas,
    parameter_vector,
    select_parameters,
)

Vector = NDArray[np.float64]  # (48,) mm, scale dimensionless
Mask = NDArray[np.bool_]  # (48,)
ModelSpec = str | Sequence[str] | NDArray[np.bool_]


def parameter_units(geometry: Geometry) -> Vector:
    """mm per unit of each parameter (48,): 1 for joints and offsets, the stroke span (mm) for scales."""
    units = np.ones(PARAMETER_COUNT)
    spans = geometry.stroke[:, 1] - geometry.stroke[:, 0]
    units[7::8] = spans
    return units


def model_mask(spec: ModelSpec) -> Mask:
    """Mask (48,) for "42", "48", comma-separated names or globs, a list of names, or a mask itself."""
    if isinstance(spec, np.ndarray):
        mask = np.asarray(spec, dtype=bool)
        if mask.shape != (PARAMETER_COUNT,):
            raise CalibrationError(f"a parameter mask has {PARAMETER_COUNT} entries, got shape {mask.shape}")
        return mask
    try:
        return select_parameters(spec)
    except ValueError as error:
        raise CalibrationError(f"model {spec!r}: {error}") from None


@dataclass(frozen=True, eq=False)
class ParameterModel:
    """Free parameters (mask) of a nominal geometry and an optional Gaussian prior toward nominal."""

    nominal: Geometry
    mask: Mask
    prior_sigma: Vector | None = None  # (48,) 1-sigma in parameter units; None = no prior

    @classmethod
    def build(cls, nominal: Geometry, model: ModelSpec = "48", prior: bool = True) -> ParameterModel:
        """The model for a spec ("42", "48", names); the prior comes from the geometry's [tolerance]."""
        mask = model_mask(model)
        if not mask.any():
            raise CalibrationError("the model selects no parameter. Fix: give 42, 48 or parameter names")
        return cls(nominal, mask, parameter_sigmas(nominal) if prior else None)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the free parameters, in PARAMETER_NAMES order."""
        return tuple(n for n, m in zip(PARAMETER_NAMES, self.mask, strict=True) if m)

    @property
    def size(self) -> int:
        """Number of free parameters."""
        return int(self.mask.sum())

    @property
    def nominal_vector(self) -> Vector:
        """All 48 nominal parameters."""
        return parameter_vector(self.nominal)

    def x0(self) -> NDArray[np.float64]:
        """The free parameters at nominal."""
        return self.nominal_vector[self.mask]

    def full(self, x: ArrayLike) -> Vector:
        """All 48 parameters with the free ones set to `x`."""
        vector = self.nominal_vector.copy()
        vector[self.mask] = np.asarray(x, dtype=np.float64)
        return vector

    def geometry(self, x: ArrayLike, name: str | None = None) -> Geometry:
        """The geometry with the free parameters set to `x` (the rest stay nominal)."""
        return geometry_from_vector(self.nominal, self.full(x), name)

    def units(self) -> NDArray[np.float64]:
        """mm per unit of each free parameter (see `parameter_units`)."""
        return parameter_units(self.nominal)[self.mask]

    def scales(self) -> NDArray[np.float64]:
        """Typical size of each free parameter's correction (its tolerance), for `x_scale`."""
        return parameter_sigmas(self.nominal)[self.mask]
