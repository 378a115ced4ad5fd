"""The geometry file's `[covariance]` table: the calibrated parameters' covariance, checked entry by entry.

Units are the parameters' own: mm² between joint coordinates and offsets, mm between one of those and a
scale, dimensionless² between scales (`kinematics.geometry.ParameterCovariance`, see docs/geometry.md);
`covariance_from_table` checks a parsed table and `covariance_lines` writes it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from kinematics.errors import GeometryError
from kinematics.geometry import ParameterCovariance
from kinematics.parameters import PARAMETER_NAMES

Fail = Callable[[str, str, str], GeometryError]
SYMMETRY_TOLERANCE = 1e-9  # relative to the largest variance
PSD_TOLERANCE = 1e-9  # a negative eigenvalue down to this fraction of the largest is rounding


def _row_label(index: int) -> str:
    return f"covariance.matrix row {index + 1}"


def covariance_from_table(table: Any, fail: Fail) -> ParameterCovariance:
    """Check a parsed `[covariance]` table and return it; every error names the entry (via `fail`)."""
    if not isinstance(table, dict):
        raise fail("covariance", "must be a table", "write a [covariance] table as docs/geometry.md shows")
    model = table.get("model")
    if not isinstance(model, str) or not model.strip():
        raise fail("covariance.model", f"expected a string such as \"48\", got {model!r}",
                   "name the calibration model the covariance belongs to")
    names = table.get("parameters")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise fail("covariance.parameters", "expected a list of parameter names",
                   'list the free parameters, e.g. ["leg1.base.x", "leg1.base.y", ...]')
    for name in names:
        if name not in PARAMETER_NAMES:
            raise fail("covariance.parameters", f"'{name}' is not a parameter name",
                       "use names such as leg3.base.x, leg3.platform.z, leg3.offset, leg3.scale")
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise fail("covariance.parameters", f"'{twice}' is listed twice", "list each parameter once")
    n = len(names)
    rows = table.get("matrix")
    if not isinstance(rows, list) or len(rows) != n:
        got = f"{len(rows)} rows" if isinstance(rows, list) else repr(rows)
        raise fail("covariance.matrix", f"expected {n} rows (one per parameter), got {got}",
                   f"write an {n}×{n} matrix, one list per row, in the order of covariance.parameters")
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != n:
            got = f"{len(row)} values" if isinstance(row, list) else repr(row)
            raise fail(_row_label(i), f"expected {n} numbers, got {got}", f"give exactly {n} numbers per row")
        for j, item in enumerate(row):
            if isinstance(item, bool) or not isinstance(item, int | float) or not math.isfinite(item):
                raise fail(_row_label(i), f"item {j + 1} is {item!r}, not a finite number",
                           "write plain finite numbers (mm², mm or dimensionless²)")
    matrix = np.array(rows, dtype=np.float64)
    scale = max(float(np.max(np.abs(np.diag(matrix)))), float(np.finfo(float).tiny))
    asymmetry = np.abs(matrix - matrix.T)
    if asymmetry.max() > SYMMETRY_TOLERANCE * scale:
        i, j = (int(k) for k in np.unravel_index(int(np.argmax(asymmetry)), asymmetry.shape))
        raise fail(_row_label(i), f"item {j + 1} is {float(matrix[i, j])!r} but row {j + 1} item {i + 1} is "
                   f"{float(matrix[j, i])!r}: the matrix is not symmetric", "write the full symmetric matrix")
    eigenvalues, vectors = np.linalg.eigh(0.5 * (matrix + matrix.T))
    if eigenvalues[0] < -PSD_TOLERANCE * max(float(eigenvalues[-1]), 0.0) or eigenvalues[-1] < 0:
        worst = int(np.argmax(np.abs(vectors[:, 0])))
        raise fail(_row_label(worst), f"the matrix is not positive semi-definite (eigenvalue {eigenvalues[0]:.3g}, "
                   f"mostly {names[worst]})", "write the covariance stewart calibrate computed, not an edited one")
    noise = table.get("noise_scale")
    if noise is not None and (isinstance(noise, bool) or not isinstance(noise, int | float)
                              or not math.isfinite(noise) or noise <= 0):
        raise fail("covariance.noise_scale", f"expected a positive number, got {noise!r}",
                   "write the noise scale (σ_true / σ_stated) or leave it out")
    ordered = sorted(range(n), key=lambda k: PARAMETER_NAMES.index(names[k]))
    return ParameterCovariance(model, tuple(names[k] for k in ordered), matrix[np.ix_(ordered, ordered)],
                               None if noise is None else float(noise))


def covariance_lines(covariance: ParameterCovariance, number: Callable[[float], str]) -> list[str]:
    """The `[covariance]` table as TOML lines, one matrix row per line (exact to the last bit)."""
    lines = ["", "[covariance]               # of the free parameters: mm², mm·(scale), scale²",
             f'model = "{covariance.model}"',
             "parameters = [" + ", ".join(f'"{n}"' for n in covariance.names) + "]"]
    if covariance.noise_scale is not None:
        lines.append(f"noise_scale = {number(covariance.noise_scale)}")
    lines.append("matrix = [")
    lines += ["  [" + ", ".join(number(v) for v in row) + "]," for row in covariance.matrix]
    lines += ["]", ""]
    return lines
