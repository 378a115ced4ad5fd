"""Observability of a pose set: noise amplification index (paper eqs. 19–20), condition number, log det.

Scaling (so that the figures compare pose sets, not units): the stacked error Jacobian J_G (6N × n) is
evaluated at the nominal geometry, each pose's six rows are whitened by the Kabsch pose information
of the geometry's platform tooling balls at 1 mm ball noise (U·J with UᵀU = C⁻¹, so position and
orientation rows both count per mm of CMM noise), and each column is expressed per mm-equivalent
(joints and offsets per mm, scales per stroke span: see `calibration.model`). With singular values
σ_1 ≥ … ≥ σ_p of that matrix, O = σ_p²/σ_1, condition = σ_1/σ_p and log det = Σ 2·ln σ_i (D-optimality).
Larger O and log det and smaller condition are better.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.frames import pose_informations
from calibration.model import ModelSpec, model_mask, parameter_units
from kinematics import Geometry, error_jacobian, readings_from_poses

Contributions = NDArray[np.float64]  # (N, 6, n) whitened, column-scaled J_G blocks
INDEX_KINDS = ("nai", "dopt", "condition")


class PoseSetFigures(NamedTuple):
    """Noise amplification index O, condition number, log det (D-optimality), pose count, singular values."""

    nai: float
    condition: float
    log_det: float
    size: int
    singular_values: NDArray[np.float64]

    def describe(self) -> str:
        """One line for the CLI."""
        return (f"{self.size} poses: noise amplification index O = {self.nai:.4g}, condition {self.condition:.4g}, "
                f"log det {self.log_det:.4g}")


def whitening_for_balls(geometry: Geometry, poses: ArrayLike, ball_sigma_mm: float = 1.0) -> NDArray[np.float64]:
    """U (N, 6, 6) with UᵀU = pose information of the platform balls at noise σ (mm)."""
    info = pose_informations(geometry.balls_platform, poses, ball_sigma_mm)
    return np.ascontiguousarray(np.swapaxes(np.linalg.cholesky(info), 1, 2))


def contributions(geometry: Geometry, poses: ArrayLike, mask: NDArray[np.bool_]) -> Contributions:
    """Whitened, column-scaled J_G blocks (N, 6, n) of poses (mm, rad) at the geometry (see module doc)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    readings = readings_from_poses(geometry, p)
    jg = error_jacobian(geometry, p, readings)[:, :, mask] / parameter_units(geometry)[mask]
    out: Contributions = np.einsum("nij,njk->nik", whitening_for_balls(geometry, p), jg)
    return out


def information(blocks: Contributions) -> NDArray[np.float64]:
    """Information matrix (n, n) Σ AᵀA of the blocks."""
    out: NDArray[np.float64] = np.einsum("nij,nik->jk", blocks, blocks)
    return out


def index_from_eigenvalues(eigenvalues: ArrayLike, kind: str = "nai") -> NDArray[np.float64]:
    """Index of information matrices from their ascending eigenvalues (..., n): nai, dopt or condition (as 1/cond)."""
    lam = np.maximum(np.asarray(eigenvalues, dtype=np.float64), 0.0)
    lo, hi = lam[..., 0], lam[..., -1]
    if kind == "nai":
        out: NDArray[np.float64] = lo / np.sqrt(np.maximum(hi, 1e-300))
    elif kind == "dopt":
        out = np.sum(np.log(np.maximum(lam, 1e-300)), axis=-1)
    elif kind == "condition":
        out = np.sqrt(lo / np.maximum(hi, 1e-300))
    else:
        raise ValueError(f"unknown index {kind!r}; use one of {', '.join(INDEX_KINDS)}")
    return out


def pose_set_figures(geometry: Geometry, poses: ArrayLike, model: ModelSpec = "48") -> PoseSetFigures:
    """O = σ_p²/σ_1, condition σ_1/σ_p and log det of the scaled stacked J_G of poses (mm, rad)."""
    mask = model_mask(model)
    blocks = contributions(geometry, poses, mask)
    s = np.linalg.svd(blocks.reshape(-1, blocks.shape[2]), compute_uv=False)
    smin, smax = float(s[-1]), float(s[0])
    return PoseSetFigures(
        nai=smin**2 / smax if smax > 0 else 0.0,
        condition=smax / smin if smin > 0 else math.inf,
        log_det=float(2.0 * np.sum(np.log(np.maximum(s, 1e-300)))),
        size=blocks.shape[0],
        singular_values=np.asarray(s, dtype=np.float64),
    )
