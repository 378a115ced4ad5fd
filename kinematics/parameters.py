"""The 48 kinematic parameters in one flat vector with stable names, and masks for any subset.

Order per leg i = 1..6: leg{i}.base.x/y/z, leg{i}.platform.x/y/z, leg{i}.offset, leg{i}.scale.
The 42-parameter model is everything but the scales; the 48-parameter model adds them.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.geometry import LEG_COUNT, Geometry

PER_LEG = ("base.x", "base.y", "base.z", "platform.x", "platform.y", "platform.z", "offset", "scale")
PARAMETERS_PER_LEG = len(PER_LEG)
PARAMETER_NAMES: tuple[str, ...] = tuple(f"leg{i}.{p}" for i in range(1, LEG_COUNT + 1) for p in PER_LEG)
PARAMETER_COUNT = len(PARAMETER_NAMES)
ParameterVector = NDArray[np.float64]  # (48,) mm and dimensionless scale
Mask = NDArray[np.bool_]  # (48,)


def parameter_vector(geometry: Geometry) -> ParameterVector:
    """The geometry's 48 parameters (mm, scale dimensionless) in PARAMETER_NAMES order."""
    return np.concatenate([geometry.base, geometry.platform, geometry.offset[:, None], geometry.scale[:, None]],
                          axis=1).reshape(-1)


def geometry_from_vector(geometry: Geometry, vector: ArrayLike, name: str | None = None) -> Geometry:
    """A copy of `geometry` with its 48 parameters replaced by `vector` (PARAMETER_NAMES order).

    The copy carries no covariance: the parameters it would describe have changed.
    """
    v = np.asarray(vector, dtype=np.float64)
    if v.shape != (PARAMETER_COUNT,):
        raise ValueError(f"a parameter vector has {PARAMETER_COUNT} entries, got shape {v.shape}")
    legs = v.reshape(LEG_COUNT, PARAMETERS_PER_LEG)
    return replace(geometry, name=geometry.name if name is None else name, base=legs[:, 0:3],
                   platform=legs[:, 3:6], offset=legs[:, 6], scale=legs[:, 7], covariance=None)


def select_parameters(spec: str | Sequence[str]) -> Mask:
    """Mask for "42", "48", or names / glob patterns ("leg*.offset", "leg3.base.*"), comma-separated or a list."""
    if isinstance(spec, str):
        if spec.strip() == "48":
            return np.ones(PARAMETER_COUNT, dtype=bool)
        if spec.strip() == "42":
            return np.array([not n.endswith(".scale") for n in PARAMETER_NAMES])
        patterns = [p.strip() for p in spec.split(",") if p.strip()]
    else:
        patterns = [p.strip() for p in spec]
    if not patterns:
        raise ValueError("empty parameter selection; give 42, 48 or names such as leg1.offset,leg*.scale")
    mask = np.zeros(PARAMETER_COUNT, dtype=bool)
    for pattern in patterns:
        hits = np.array([fnmatch.fnmatchcase(n, pattern) for n in PARAMETER_NAMES])
        if not hits.any():
            raise ValueError(f"'{pattern}' names no parameter; names look like leg3.base.x, leg3.platform.z, "
                             "leg3.offset, leg3.scale (globs allowed: leg*.offset)")
        mask |= hits
    return mask


def parameter_indices(names: Sequence[str]) -> NDArray[np.int64]:
    """Positions (n,) of parameter names (such as a covariance's) in the 48-parameter vector."""
    return np.array([PARAMETER_NAMES.index(n) for n in names], dtype=np.int64)


def parameter_sigmas(geometry: Geometry) -> ParameterVector:
    """Prior 1-sigma of each parameter from the geometry's tolerances (mm; scale dimensionless)."""
    t = geometry.tolerance
    per_leg = np.array([t.joint] * 6 + [t.offset, t.scale])
    return np.tile(per_leg, LEG_COUNT)
