"""Robust losses for the forward fit: soft_l1 or huber on the data rows (in σ), plain squares on the prior rows.

scipy's own `loss=` acts on every row; a tolerance prior must stay quadratic, so the loss is a callable
that returns (ρ, ρ', ρ'') per row as `scipy.optimize.least_squares` expects.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]
Loss = Callable[[FloatArray], FloatArray]  # squared residuals (m,) -> (3, m): ρ, ρ', ρ''
ROBUST_LOSSES = ("soft_l1", "huber")


def robust_loss(kind: str, threshold: float, n_data: int) -> Loss:
    """scipy loss callable: `kind` on the first n_data residuals with `threshold` in σ, squares on the rest."""
    if kind not in ROBUST_LOSSES:
        raise CalibrationError(f"unknown robust loss {kind!r}. Fix: use one of {', '.join(ROBUST_LOSSES)} or none")
    c2 = threshold**2

    def loss(z: FloatArray) -> FloatArray:
        out = np.empty((3, z.size))
        out[0], out[1], out[2] = z, 1.0, 0.0
        u = z[:n_data] / c2
        if kind == "huber":
            big = u > 1.0
            root = np.sqrt(np.where(big, u, 1.0))
            out[0, :n_data] = c2 * np.where(big, 2.0 * root - 1.0, u)
            out[1, :n_data] = np.where(big, 1.0 / root, 1.0)
            out[2, :n_data] = np.where(big, -0.5 / (root**3 * c2), 0.0)
        else:
            t = 1.0 + u
            out[0, :n_data] = c2 * 2.0 * (np.sqrt(t) - 1.0)
            out[1, :n_data] = t**-0.5
            out[2, :n_data] = -0.5 * t**-1.5 / c2
        return out

    return loss


def row_weights(loss: Loss | None, residual: FloatArray, n_data: int) -> FloatArray:
    """Robust weights ρ'(r²) (m,) of every row at the solution: 1 on the prior rows and without a loss."""
    weights = np.ones(residual.size)
    if loss is not None:
        weights[:n_data] = loss(residual**2)[1][:n_data]
    return weights
