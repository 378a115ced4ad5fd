"""Predicted pose accuracy of a calibrated geometry: its parameter covariance through the error Jacobian.

The pose error is the validation's: FK(calibrated geometry; true readings) − true pose. At fixed readings
it is J_G·(ρ̂ − ρ) to first order, so with ρ̂ − ρ ~ N(0, Σ_ρ) the error is Gaussian with Σ_pose = J_G Σ_ρ J_Gᵀ
over the free parameters. Orientation is taken as the small rotation vector E(θ)·δθ (rad), as
`calibration.validate.rotation_angles` measures it. The 95 % bound is the radius of the ball that holds 95 %
of that 3-D Gaussian: the quantile of the generalized χ² Σ λ_k z_k², computed exactly (not a Gaussian
approximation), see `gaussian_radius`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from kinematics import Geometry, error_jacobian, parameter_indices, readings_from_poses

FloatArray = NDArray[np.float64]
UM_PER_MM = 1000.0
ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
INSIDE, OUTSIDE_WORKSPACE, OUTSIDE_STROKE = "inside", "outside workspace", "outside stroke"
CHUNK = 4096  # poses per Jacobian batch (memory: CHUNK × 6 × 48 doubles)
_NODES = 16  # Gauss–Legendre nodes per axis of the octant quadrature (5 digits even for rank-1 Σ)
_ITERATIONS = 12  # safeguarded Newton steps: quadratic from 1.8·√tr Σ, bisection of the bracket when a step leaves it
_SETTLED = 1e-12  # |P(r) − p| at which the radius is taken


def _octant_quadrature() -> tuple[FloatArray, FloatArray]:
    """Squared direction cosines (G, 3) and weights (G,) summing to 1 over the unit sphere's first octant."""
    t, wt = np.polynomial.legendre.leggauss(_NODES)
    cos_theta, w_theta = 0.5 * (t + 1.0), 0.5 * wt  # on [0, 1], dt = sinθ dθ
    phi, w_phi = 0.25 * math.pi * (t + 1.0), 0.25 * math.pi * wt  # on [0, π/2]
    c, p = np.meshgrid(cos_theta, phi, indexing="ij")
    s2 = 1.0 - c**2
    directions = np.stack([s2 * np.cos(p) ** 2, s2 * np.sin(p) ** 2, c**2], axis=-1).reshape(-1, 3)
    weights = np.outer(w_theta, w_phi).reshape(-1) / (0.5 * math.pi)
    return directions, weights


_DIRECTIONS, _WEIGHTS = _octant_quadrature()


def _chi3_cdf(x: FloatArray) -> FloatArray:
    """P(‖z‖ ≤ x) for a standard 3-D Gaussian z (the χ distribution with 3 degrees of freedom)."""
    from scipy.special import erf  # here, not at import: every `stewart` command imports this module

    out: FloatArray = erf(x / math.sqrt(2.0)) - math.sqrt(2.0 / math.pi) * x * np.exp(-0.5 * x**2)
    return out


def _probability_and_density(lam: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray]:
    """P(‖e‖ ≤ r) and its derivative in r (N,), for eigenvalues (N, 3) ≥ 0 and radii (N,)."""
    stretch = np.sqrt(lam @ _DIRECTIONS.T)  # (N, G) ‖Σ^½ u‖
    flat = stretch <= 0
    safe = np.where(flat, 1.0, stretch)
    x = np.where(flat, 0.0, r[:, None] / safe)
    inner = np.where(flat, 1.0, _chi3_cdf(x))
    density = np.where(flat, 0.0, math.sqrt(2.0 / math.pi) * x**2 * np.exp(-0.5 * x**2) / safe)
    return inner @ _WEIGHTS, density @ _WEIGHTS


def ball_probability(eigenvalues: ArrayLike, radius: ArrayLike) -> FloatArray:
    """P(‖e‖ ≤ r) (N,) for e ~ N(0, Σ) with eigenvalues (N, 3) of Σ and radii (N,), same units squared/plain.

    Writing e = Σ^½ z with z = ρ·u (u on the unit sphere), ‖e‖ ≤ r ⇔ ρ ≤ r / ‖Σ^½ u‖, so the probability is
    the sphere average of the χ₃ CDF at r / √(Σ λ_k u_k²): exact, smooth, and done by Gauss–Legendre.
    """
    lam = np.maximum(np.asarray(eigenvalues, dtype=np.float64).reshape(-1, 3), 0.0)
    return _probability_and_density(lam, np.asarray(radius, dtype=np.float64).reshape(-1))[0]


def _radius(lam: FloatArray, probability: float) -> FloatArray:
    root = np.sqrt(np.sum(lam, axis=1))
    # the quantile lies between 0 and √(χ²₁(p)·tr Σ) (all variance in one direction), below 3.3·√tr Σ
    low, high, r = np.zeros(len(lam)), 3.5 * root, 1.8 * root
    for _ in range(_ITERATIONS):
        p, density = _probability_and_density(lam, r)
        if np.all(np.abs(p - probability) < _SETTLED):
            break
        below = p < probability
        low, high = np.where(below, r, low), np.where(below, high, r)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = r - (p - probability) / density
        inside = np.isfinite(step) & (step > low) & (step < high)
        r = np.where(inside, step, 0.5 * (low + high))
    return r


def gaussian_radius(covariances: ArrayLike, probability: float = 0.95) -> FloatArray:
    """Radius (N,) of the ball about 0 holding `probability` of N(0, Σ) for covariances (N, 3, 3).

    Isotropic Σ = s²·I gives s·√χ²₃(p) (= 1.614·√tr Σ at 95 %); one direction only gives 1.960·√tr Σ.
    """
    if not 0.0 < probability <= 0.999:
        raise CalibrationError(f"probability {probability} is not in (0, 0.999]")
    cov = np.asarray(covariances, dtype=np.float64).reshape(-1, 3, 3)
    lam = np.maximum(np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, 1, 2))), 0.0)
    out: FloatArray = np.concatenate([_radius(lam[k:k + CHUNK], probability) for k in range(0, len(lam), CHUNK)]
                                     or [np.zeros(0)])
    return out


def euler_rate_maps(poses: ArrayLike) -> FloatArray:
    """E(θ) (N, 3, 3): rotation vector = E·d(roll, pitch, yaw) for the project's ZYX angles (rad)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    cp, sp = np.cos(p[:, 4]), np.sin(p[:, 4])
    cy, sy = np.cos(p[:, 5]), np.sin(p[:, 5])
    zero, one = np.zeros_like(cp), np.ones_like(cp)
    return np.stack([np.stack([cy * cp, -sy, zero], 1), np.stack([sy * cp, cy, zero], 1),
                     np.stack([-sp, zero, one], 1)], axis=1)


@dataclass(frozen=True, eq=False)
class AccuracyMap:
    """Predicted 1σ pose error at poses (N, 6; mm, rad): position (mm²) and rotation-vector (rad²) covariances.

    Poses outside the workspace box or the stroke have status OUTSIDE_* and NaN covariances (no extrapolation).
    """

    poses: FloatArray
    status: tuple[str, ...]
    position_covariance: FloatArray  # (N, 3, 3) mm²
    orientation_covariance: FloatArray  # (N, 3, 3) rad², rotation vector

    @property
    def inside(self) -> NDArray[np.bool_]:
        """True (N,) where the pose is inside the workspace and the stroke."""
        return np.array([s == INSIDE for s in self.status], dtype=bool)

    @property
    def sigma_axes_um(self) -> FloatArray:
        """1σ position error along x, y, z (N, 3) in µm."""
        return np.sqrt(np.maximum(np.diagonal(self.position_covariance, axis1=1, axis2=2), 0.0)) * UM_PER_MM

    @property
    def sigma_position_um(self) -> FloatArray:
        """RMS length of the position error (N,) µm: √tr Σ_p."""
        return np.sqrt(np.maximum(np.trace(self.position_covariance, axis1=1, axis2=2), 0.0)) * UM_PER_MM

    @property
    def sigma_orientation_arcsec(self) -> FloatArray:
        """RMS rotation angle of the orientation error (N,) arcsec: √tr Σ_ω."""
        return np.sqrt(np.maximum(np.trace(self.orientation_covariance, axis1=1, axis2=2), 0.0)) * ARCSEC_PER_RAD

    def bound95_position_um(self) -> FloatArray:
        """Radius (N,) µm that holds 95 % of the position errors (NaN outside)."""
        return _bound(self.position_covariance) * UM_PER_MM

    def bound95_orientation_arcsec(self) -> FloatArray:
        """Rotation angle (N,) arcsec that 95 % of the orientation errors stay below (NaN outside)."""
        return _bound(self.orientation_covariance) * ARCSEC_PER_RAD


def _bound(covariances: FloatArray) -> FloatArray:
    out = np.full(len(covariances), np.nan)
    ok = np.all(np.isfinite(covariances), axis=(1, 2))
    if ok.any():
        out[ok] = gaussian_radius(covariances[ok])
    return out


def pose_status(geometry: Geometry, poses: ArrayLike) -> tuple[str, ...]:
    """INSIDE, OUTSIDE_WORKSPACE (beyond the box) or OUTSIDE_STROKE (a reading beyond its stroke) per pose."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    span = geometry.workspace_max - geometry.workspace_min
    slack = 1e-9 * span
    in_box = np.all((p >= geometry.workspace_min - slack) & (p <= geometry.workspace_max + slack), axis=1)
    readings = readings_from_poses(geometry, p)
    in_stroke = np.all((readings >= geometry.stroke[:, 0]) & (readings <= geometry.stroke[:, 1]), axis=1)
    return tuple(INSIDE if b and s else OUTSIDE_WORKSPACE if not b else OUTSIDE_STROKE
                 for b, s in zip(in_box, in_stroke, strict=True))


def pose_covariances_of(geometry: Geometry, poses: FloatArray, indices: NDArray[np.int64],
                        matrix: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Position (N, 3, 3) mm² and rotation-vector (N, 3, 3) rad² covariance of the pose error at poses."""
    position, orientation = np.empty((len(poses), 3, 3)), np.empty((len(poses), 3, 3))
    for start in range(0, len(poses), CHUNK):
        part = poses[start:start + CHUNK]
        jac = error_jacobian(geometry, part, readings_from_poses(geometry, part))[:, :, indices]
        jp, jo = jac[:, :3], euler_rate_maps(part) @ jac[:, 3:]
        position[start:start + CHUNK] = jp @ matrix @ np.swapaxes(jp, 1, 2)
        orientation[start:start + CHUNK] = jo @ matrix @ np.swapaxes(jo, 1, 2)
    return position, orientation


def predict_accuracy(geometry: Geometry, poses: ArrayLike) -> AccuracyMap:
    """The predicted pose error of a calibrated geometry (with a covariance) at poses (N, 6; mm, rad)."""
    if geometry.covariance is None:
        raise CalibrationError(f"geometry '{geometry.name}' carries no parameter covariance, so its accuracy is "
                               "unknown. Fix: use the geometry 'stewart calibrate -o CAL.toml' wrote")
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(p)):
        raise CalibrationError("poses contain NaN or infinity. Fix: give finite poses in mm and degrees")
    status = pose_status(geometry, p)
    inside = np.array([s == INSIDE for s in status], dtype=bool)
    position, orientation = np.full((len(p), 3, 3), np.nan), np.full((len(p), 3, 3), np.nan)
    if inside.any():
        cov = geometry.covariance
        position[inside], orientation[inside] = pose_covariances_of(geometry, p[inside], parameter_indices(cov.names),
                                                                 cov.matrix)
    return AccuracyMap(p, status, position, orientation)
