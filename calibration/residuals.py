"""Pure residuals and their Jacobians: the forward (pose) and the inverse (implicit leg) method.

Forward, per sample: U·(measured pose − FK(readings; θ)) with UᵀU = C⁻¹ the inverse pose covariance, so mm
and rad are never added raw (paper eqs. 15–18 as a weighted fit); its Jacobian is −U·J_G with
J_G = `kinematics.error_jacobian`. Inverse, per leg and sample: ‖R·a_i + p − b_i‖ − offset_i − (1 + scale_i)·s_i.
With a prior, rows (θ − θ_nominal)/σ_tolerance follow the data rows (MAP / Tikhonov toward nominal).
FK tolerances follow the rig's size (`fk_settings`). No function here changes the model or the samples.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from calibration.model import ParameterModel
from calibration.samples import SampleSet
from kinematics import (
    FKSettings,
    Geometry,
    error_jacobian,
    forward_kinematics_batch,
    inverse_kinematics,
    leg_jacobians,
)

FloatArray = NDArray[np.float64]
FAILED_RESIDUAL = 1e6  # whitened residual of a sample whose FK fails during the search
FK_RELATIVE_TOL = 5e-14  # FK residual tolerance per mm of leg length (0.1 nm on a 2 m leg, ~200 ulp)


def fk_settings(geometry: Geometry) -> FKSettings:
    """FK tolerances scaled to the rig: residual and step per mm of its mean mid-stroke leg length."""
    length = float(np.mean(geometry.offset + np.mean(geometry.stroke, axis=1)))
    return FKSettings(residual_tol=FK_RELATIVE_TOL * length, step_tol=0.1 * FK_RELATIVE_TOL * length)


def wrap_angles(angles: ArrayLike) -> FloatArray:
    """Angles (rad) wrapped to [-π, π)."""
    a = np.asarray(angles, dtype=np.float64)
    return (a + math.pi) % (2 * math.pi) - math.pi


def pose_difference(measured: ArrayLike, predicted: ArrayLike) -> FloatArray:
    """measured − predicted (N, 6) in mm and rad, angles wrapped."""
    d = np.asarray(measured, dtype=np.float64) - np.asarray(predicted, dtype=np.float64)
    d[..., 3:] = wrap_angles(d[..., 3:])
    return d


def prior_rows(x: FloatArray, model: ParameterModel) -> FloatArray:
    """(θ − θ_nominal)/σ (n,) of the free parameters, or nothing without a prior."""
    if model.prior_sigma is None:
        return np.empty(0)
    return (x - model.x0()) / model.prior_sigma[model.mask]


def forward_residual(x: ArrayLike, model: ParameterModel, samples: SampleSet) -> FloatArray:
    """Whitened pose residuals (6N,) [+ prior rows (n,)] of the forward method; failed FK -> FAILED_RESIDUAL."""
    xv = np.asarray(x, dtype=np.float64)
    geometry = model.geometry(xv)
    fk = forward_kinematics_batch(geometry, samples.readings, samples.poses, fk_settings(geometry))
    error = pose_difference(samples.poses, fk.poses)
    error[~fk.ok] = 0.0
    data = np.einsum("nij,nj->ni", samples.whitening, error)
    data[~fk.ok] = FAILED_RESIDUAL
    return np.concatenate([data.reshape(-1), prior_rows(xv, model)])


def forward_jacobian(x: ArrayLike, model: ParameterModel, samples: SampleSet) -> FloatArray:
    """Jacobian (6N [+ n], n) of `forward_residual`: −U·J_G on the free columns, 1/σ on the prior rows."""
    geometry = model.geometry(np.asarray(x, dtype=np.float64))
    fk = forward_kinematics_batch(geometry, samples.readings, samples.poses, fk_settings(geometry))
    poses = np.where(fk.ok[:, None], fk.poses, samples.poses)
    jg = error_jacobian(geometry, poses, samples.readings)[:, :, model.mask]
    data = -np.einsum("nij,njk->nik", samples.whitening, jg)
    data[~fk.ok] = 0.0
    rows = [data.reshape(-1, model.size)]
    if model.prior_sigma is not None:
        rows.append(np.diag(1.0 / model.prior_sigma[model.mask]))
    return np.concatenate(rows, axis=0)


def whitened_jacobian(geometry: Geometry, model: ParameterModel, samples: SampleSet) -> FloatArray:
    """U·J_G (6N, n) of the free parameters at the measured poses: the data rows at `geometry`, sign aside."""
    jg = error_jacobian(geometry, samples.poses, samples.readings)[:, :, model.mask]
    out: FloatArray = np.einsum("nij,njk->nik", samples.whitening, jg).reshape(-1, model.size)
    return out


def leg_residual_sigmas(geometry: Geometry, samples: SampleSet) -> FloatArray:
    """Sigma (N, 6) mm of each implicit leg residual, from the pose covariance through d(length)/d(pose)."""
    if samples.covariances is None:
        raise CalibrationError("leg residual sigmas need pose covariances. Fix: give the samples covariances "
                               "(identify adds them from the ball noise)")
    _, jac = leg_jacobians(geometry, samples.poses)
    var = np.einsum("nli,nij,nlj->nl", jac, samples.covariances, jac)
    return np.sqrt(np.maximum(var, 1e-30))


def inverse_residual(x: ArrayLike, model: ParameterModel, samples: SampleSet,
                     sigmas: FloatArray | None = None) -> FloatArray:
    """Implicit leg residuals (6N,) in units of their sigma (mm when `sigmas` is None) [+ prior rows]."""
    xv = np.asarray(x, dtype=np.float64)
    geometry = model.geometry(xv)
    ik = inverse_kinematics(geometry, samples.poses)
    g = ik.lengths - geometry.offset - (1.0 + geometry.scale) * samples.readings
    if sigmas is not None:
        g = g / sigmas
    return np.concatenate([g.reshape(-1), prior_rows(xv, model)])
