"""Frame fitting: a rigid pose from measured tooling balls (Kabsch/Horn), its residual and covariance.

`fit_pose(model, measured, sigma)` finds the pose T with measured ≈ T(model) in least squares: for the
platform balls (platform frame) measured in the base frame it is the platform pose; for the base balls
(base frame) measured by the CMM it is the base frame in the CMM frame, the registration that
`cmm_to_base` applies. The covariance is σ²(JᵀJ)⁻¹ of the linearised fit with isotropic ball noise σ.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from kinematics import Geometry, euler_from_matrices, rotation_matrices

Points = NDArray[np.float64]  # (M, 3) mm
Pose = NDArray[np.float64]  # (6,) mm, rad
Poses = NDArray[np.float64]  # (N, 6) mm, rad
Covariance = NDArray[np.float64]  # (6, 6) mm², mm·rad, rad²


class FrameFit(NamedTuple):
    """Fitted pose (6,) mm/rad, rms ball residual in mm, pose covariance (6, 6), residuals (M, 3) mm."""

    pose: Pose
    rms: float
    covariance: Covariance
    residuals: Points


class FrameFits(NamedTuple):
    """Batch of fits: poses (N, 6), rms (N,) mm, covariances (N, 6, 6), residuals (N, M, 3) mm."""

    poses: Poses
    rms: NDArray[np.float64]
    covariances: NDArray[np.float64]
    residuals: NDArray[np.float64]


def _check_model(model: NDArray[np.float64]) -> None:
    if model.ndim != 2 or model.shape[1] != 3 or model.shape[0] < 3:
        raise CalibrationError(f"a frame fit needs at least 3 points of shape (M, 3), got {model.shape}. "
                               "Fix: measure at least three tooling balls")
    centred = model - model.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-6 * max(1.0, float(np.abs(centred).max()))) < 2:
        raise CalibrationError("the tooling balls are collinear, so they cannot fix a frame. "
                               "Fix: use three or more balls that are not on one line")


def pose_covariances(model_points: ArrayLike, poses: ArrayLike, point_sigma_mm: float) -> NDArray[np.float64]:
    """Covariances (N, 6, 6) of poses fitted to M balls with isotropic noise σ (mm): σ²(JᵀJ)⁻¹."""
    covariances = np.asarray(np.linalg.inv(pose_informations(model_points, poses, point_sigma_mm)), dtype=np.float64)
    return 0.5 * (covariances + np.swapaxes(covariances, 1, 2))


def pose_informations(model_points: ArrayLike, poses: ArrayLike, point_sigma_mm: float) -> NDArray[np.float64]:
    """Fisher information (N, 6, 6) of the pose from M balls with isotropic noise σ (mm): JᵀJ/σ²."""
    model = np.asarray(model_points, dtype=np.float64)
    _check_model(model)
    if not point_sigma_mm > 0:
        raise CalibrationError(f"ball noise sigma must be > 0 mm, got {point_sigma_mm}")
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    rot = rotation_matrices(p[:, 3:])
    q = np.einsum("nij,mj->nmi", rot, model)  # R·m, (N, M, 3)
    cp, sp = np.cos(p[:, 4]), np.sin(p[:, 4])
    cy, sy = np.cos(p[:, 5]), np.sin(p[:, 5])
    zero, one = np.zeros_like(cp), np.ones_like(cp)
    axes = np.stack([np.stack([cy * cp, sy * cp, -sp], 1), np.stack([-sy, cy, zero], 1),
                     np.stack([zero, zero, one], 1)], axis=1)  # (N, 3 angles, 3) rotation axes ω
    jac = np.empty((p.shape[0], model.shape[0], 3, 6))
    jac[..., :3] = np.eye(3)
    jac[..., 3:] = np.cross(axes[:, None, :, :], q[:, :, None, :]).transpose(0, 1, 3, 2)  # ω × (R·m)
    info = np.einsum("nmij,nmik->njk", jac, jac) / point_sigma_mm**2
    return 0.5 * (info + np.swapaxes(info, 1, 2))


def fit_poses(model_points: ArrayLike, measured_points: ArrayLike, point_sigma_mm: float) -> FrameFits:
    """Kabsch fit of (N, M, 3) measured points to (M, 3) model points; see `fit_pose`."""
    model = np.asarray(model_points, dtype=np.float64)
    _check_model(model)
    measured = np.asarray(measured_points, dtype=np.float64)
    if measured.ndim == 2:
        measured = measured[None]
    if measured.shape[1:] != model.shape:
        raise CalibrationError(f"measured points {measured.shape[1:]} do not match the model's {model.shape}. "
                               "Fix: give one measured point per tooling ball, in the same order")
    if not np.all(np.isfinite(measured)):
        raise CalibrationError("measured points contain NaN or infinity. Fix: re-measure the balls")
    cm = model.mean(axis=0)
    cd = measured.mean(axis=1)
    h = np.einsum("mi,nmj->nij", model - cm, measured - cd[:, None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("nji,nkj->nik", vt, u)))  # det(V·Uᵀ)
    corr = np.ones((measured.shape[0], 3))
    corr[:, 2] = np.where(d == 0, 1.0, d)
    rot = np.einsum("nji,nj,nkj->nik", vt, corr, u)  # V·D·Uᵀ
    t = cd - np.einsum("nij,j->ni", rot, cm)
    poses = np.concatenate([t, euler_from_matrices(rot)], axis=1)
    residuals = measured - (np.einsum("nij,mj->nmi", rot, model) + t[:, None, :])
    rms = np.sqrt(np.mean(np.sum(residuals**2, axis=2), axis=1))
    return FrameFits(poses, rms, pose_covariances(model, poses, point_sigma_mm), residuals)


def fit_pose(model_points: ArrayLike, measured_points: ArrayLike, point_sigma_mm: float) -> FrameFit:
    """Pose (mm, rad) T with measured ≈ R·model + t, rms residual (mm) and covariance for ball noise σ (mm)."""
    fits = fit_poses(model_points, np.asarray(measured_points, dtype=np.float64)[None], point_sigma_mm)
    return FrameFit(fits.poses[0], float(fits.rms[0]), fits.covariances[0], fits.residuals[0])


def register_base(geometry: Geometry, base_balls_cmm: ArrayLike, point_sigma_mm: float) -> FrameFit:
    """The base frame in the CMM frame (mm, rad), fitted to the base tooling balls measured by the CMM."""
    return fit_pose(geometry.balls_base, base_balls_cmm, point_sigma_mm)


def cmm_to_base(registration: FrameFit, points_cmm: ArrayLike) -> NDArray[np.float64]:
    """Points (..., 3) in the CMM frame expressed in the base frame, by the registration from `register_base`."""
    pose = registration.pose
    rot = rotation_matrices(pose[3:])[0]
    return (np.asarray(points_cmm, dtype=np.float64) - pose[:3]) @ rot


def measure_platform(geometry: Geometry, platform_balls_cmm: ArrayLike, registration: FrameFit,
                     point_sigma_mm: float) -> FrameFit:
    """Platform pose in the base frame (mm, rad) from its tooling balls measured in the CMM frame."""
    return fit_pose(geometry.balls_platform, cmm_to_base(registration, platform_balls_cmm), point_sigma_mm)
