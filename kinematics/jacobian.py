"""Leg Jacobian and the error Jacobian J_G (paper eq. 13) by the implicit-function theorem.

With g_i(x, ρ) = ‖R·a_i + p − b_i‖ − offset_i − (1 + scale_i)·s_i = 0 at fixed readings s,
dx/dρ = −(∂g/∂x)⁻¹ ∂g/∂ρ, where ∂g/∂x is the 6×6 leg Jacobian and ∂g/∂ρ is block-sparse per leg:
∂g_i/∂b_i = −n_i, ∂g_i/∂a_i = Rᵀn_i, ∂g_i/∂offset_i = −1, ∂g_i/∂scale_i = −s_i.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import _kernels as k
from kinematics.geometry import Geometry
from kinematics.parameters import PARAMETERS_PER_LEG
from kinematics.pose import Poses, rotation_matrices

ErrorJacobians = NDArray[np.float64]  # (N, 6, 48) d(pose)/d(parameters)


def leg_jacobians(geometry: Geometry, poses: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Leg lengths (N, 6) mm and d(length)/d(pose) (N, 6, 6) at (N, 6) poses in mm and rad."""
    p: Poses = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 6)
    lengths = np.empty((p.shape[0], 6))
    jacobians = np.empty((p.shape[0], 6, 6))
    k.leg_jacobians(geometry.base, geometry.platform, p, lengths, jacobians)
    return lengths, jacobians


def leg_jacobian(geometry: Geometry, pose: ArrayLike) -> NDArray[np.float64]:
    """d(length)/d(pose) (6, 6) at one pose: rows [n_i, ((R·a_i) × n_i)ᵀ·E(θ)], mm/mm and mm/rad."""
    return leg_jacobians(geometry, pose)[1][0]


def characteristic_length(geometry: Geometry) -> float:
    """The platform joint radius in mm: the column scaling that makes rotation columns comparable to mm."""
    return max(float(np.mean(np.linalg.norm(geometry.platform[:, :2], axis=1))), 1.0)


def scaled_condition(geometry: Geometry, pose: ArrayLike) -> float:
    """Condition number of the leg Jacobian with the rotation columns divided by the platform radius."""
    jac = leg_jacobian(geometry, pose) * np.r_[np.ones(3), np.full(3, 1.0 / characteristic_length(geometry))]
    return float(np.linalg.cond(jac))


def error_jacobian(geometry: Geometry, poses: ArrayLike, readings: ArrayLike) -> ErrorJacobians:
    """J_G (N, 6, 48): d(pose)/d(parameters) at fixed readings (mm), poses in mm and rad, pose rows [mm, rad]."""
    p = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 6)
    s = np.asarray(readings, dtype=np.float64).reshape(-1, 6)
    _, a = leg_jacobians(geometry, p)
    a_inv = np.linalg.inv(a)  # (N, 6, 6): columns are d(pose)/d(g_i)
    normals = a[:, :, :3]  # (N, 6, 3) unit leg vectors n_i
    rotated = np.einsum("nji,nlj->nli", rotation_matrices(p[:, 3:]), normals)  # Rᵀ n_i
    partials = np.empty((p.shape[0], 6, PARAMETERS_PER_LEG))
    partials[:, :, 0:3] = -normals
    partials[:, :, 3:6] = rotated
    partials[:, :, 6] = -1.0
    partials[:, :, 7] = -s
    jac = -a_inv[:, :, :, None] * partials[:, None, :, :]  # (N, 6 pose, 6 legs, 8)
    return jac.reshape(p.shape[0], 6, 6 * PARAMETERS_PER_LEG)
