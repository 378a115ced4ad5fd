"""Initial values by the inverse (implicit) method: six independent per-leg fits (the paper's conclusion:
start the forward method from the inverse solution).

Per leg i and sample: ‖R·a_i + p − b_i‖ − offset_i − (1 + scale_i)·s_i, divided by its σ from the pose
covariance, with the prior rows of that leg's free parameters when the model has a prior.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calibration.model import ParameterModel
from calibration.residuals import leg_residual_sigmas
from calibration.samples import SampleSet
from kinematics import parameter_sigmas, rotation_matrices

FloatArray = NDArray[np.float64]


def _leg_fit(model: ParameterModel, samples: SampleSet, sigmas: FloatArray, leg: int,
             vector: FloatArray) -> FloatArray:
    """Fit one leg's free parameters by the implicit residual; returns the updated 48-vector."""
    cols = np.arange(8 * leg, 8 * leg + 8)
    free = model.mask[cols]
    if not free.any():
        return vector
    rotations = rotation_matrices(samples.poses[:, 3:])
    s = samples.readings[:, leg]
    w = 1.0 / sigmas[:, leg]
    prior = None if model.prior_sigma is None else model.prior_sigma[cols][free]
    start = vector[cols][free]

    def unpack(xl: FloatArray) -> FloatArray:
        p = vector[cols].copy()
        p[free] = xl
        return p

    def fun(xl: FloatArray) -> FloatArray:
        p = unpack(xl)
        legv = rotations @ p[3:6] + samples.poses[:, :3] - p[0:3]
        out = (np.linalg.norm(legv, axis=1) - p[6] - (1.0 + p[7]) * s) * w
        return out if prior is None else np.concatenate([out, (xl - start) / prior])

    def jac(xl: FloatArray) -> FloatArray:
        p = unpack(xl)
        legv = rotations @ p[3:6] + samples.poses[:, :3] - p[0:3]
        n = legv / np.linalg.norm(legv, axis=1)[:, None]
        full = np.empty((s.size, 8))
        full[:, 0:3] = -n
        full[:, 3:6] = np.einsum("nji,nj->ni", rotations, n)
        full[:, 6] = -1.0
        full[:, 7] = -s
        out = full[:, free] * w[:, None]
        return out if prior is None else np.concatenate([out, np.diag(1.0 / prior)])

    from scipy.optimize import least_squares  # here, not at import: see calibration.identify

    method = "lm" if s.size + (0 if prior is None else prior.size) >= int(free.sum()) else "trf"
    result = least_squares(fun, start, jac=jac, method=method, x_scale=parameter_sigmas(model.nominal)[cols][free],
                           xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
    out = vector.copy()
    out[cols[free]] = result.x
    return out


def inverse_identify(model: ParameterModel, samples: SampleSet) -> FloatArray:
    """Initial values (n,) of the free parameters by the inverse (implicit) method, one fit per leg."""
    sigmas = leg_residual_sigmas(model.nominal, samples)
    vector = model.nominal_vector
    for leg in range(6):
        vector = _leg_fit(model, samples, sigmas, leg, vector)
    return vector[model.mask]
