"""Parameter identification: the inverse method for the start, then the forward method by Levenberg–Marquardt.

The rooms: `residuals` (pure forward/inverse residuals and the analytic Jacobian), `initial` (the inverse
start), `robust` (losses that spare the prior rows), `observability` (the one SVD: rank, condition,
weakest combinations), `noise` (the scale of the pose covariances, learnt from the residuals) and
`report` (text and JSON). `identify` puts them together and returns a plain `CalibrationResult`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from calibration.errors import CalibrationError, ConvergenceError
from calibration.frames import pose_covariances
from calibration.initial import inverse_identify
from calibration.model import ModelSpec, ParameterModel, parameter_units
from calibration.noise import (
    MAX_ROUNDS,
    NOISE_MODES,
    SETTLED,
    NoiseEstimate,
    NoiseStatistics,
    effective_parameters,
    update,
)
from calibration.observability import Observability, check_identifiable, observability_of
from calibration.residuals import (
    FAILED_RESIDUAL,
    forward_jacobian,
    forward_residual,
    pose_difference,
    wrap_angles,
)
from calibration.robust import ROBUST_LOSSES, Loss, robust_loss, row_weights
from calibration.samples import SampleSet
from kinematics import Geometry, ParameterCovariance, parameter_vector

if TYPE_CHECKING:  # scipy.optimize is imported where a fit runs: `stewart run` and the sim never need it
    from scipy.optimize import OptimizeResult

__all__ = [
    "DEFAULT_BALL_SIGMA_MM", "ROBUST_LOSSES", "CalibrationResult", "Outlier", "estimation_error",
    "forward_jacobian", "forward_residual", "identify", "pose_difference", "with_default_covariances",
    "wrap_angles",
]

FloatArray = NDArray[np.float64]
DEFAULT_BALL_SIGMA_MM = 0.01  # assumed CMM ball noise when samples carry no covariance
OUTLIER_SIGMA = math.sqrt(22.458)  # χ², 6 dof, 99.9 %: a sample this far out is reported
STARTS = ("inverse", "nominal")


@dataclass(frozen=True)
class Outlier:
    """A sample whose whitened residual norm is large, with its robust weight (1 = not down-weighted)."""

    index: int
    label: str
    residual_sigma: float
    weight: float


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Identified geometry, estimates with covariance and ±σ, fit quality, identifiability and outliers."""

    geometry: Geometry
    nominal: Geometry
    names: tuple[str, ...]
    mask: NDArray[np.bool_]
    estimates: FloatArray  # (n,) mm, scale dimensionless
    nominal_values: FloatArray  # (n,)
    covariance: FloatArray  # (n, n)
    sigma: FloatArray  # (n,)
    chi2: float  # data part of the whitened cost
    dof: int
    noise_assumed: bool  # covariances came from the ball noise (given or default), not from the samples
    noise: NoiseEstimate  # the noise scale the residuals support, and whether the fit used it
    observability: Observability
    outliers: tuple[Outlier, ...]
    evaluations: int
    message: str
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def corrections(self) -> FloatArray:
        """estimates − nominal (n,), mm and dimensionless."""
        return self.estimates - self.nominal_values

    @property
    def reduced_chi2(self) -> float:
        """χ²/(6N − n) against the covariances the fit used: near 1 when they describe the noise."""
        return self.chi2 / max(self.dof, 1)


def with_default_covariances(nominal: Geometry, samples: SampleSet,
                             ball_sigma_mm: float = DEFAULT_BALL_SIGMA_MM) -> tuple[SampleSet, bool]:
    """Samples with pose covariances: their own, or the ball-fit covariance for noise σ (mm); True if assumed."""
    if samples.covariances is not None:
        return samples, False
    return samples.with_covariances(pose_covariances(nominal.balls_platform, samples.poses, ball_sigma_mm)), True


def _start(model: ParameterModel, samples: SampleSet, start: str) -> FloatArray:
    """The start (n,): the inverse solution, or nominal where FK fails from it; raises if FK fails at nominal."""
    n_data = 6 * len(samples)
    x0 = inverse_identify(model, samples) if start == "inverse" else model.x0()
    if start == "inverse" and np.any(forward_residual(x0, model, samples)[:n_data] == FAILED_RESIDUAL):
        x0 = model.x0()
    failed = np.flatnonzero(forward_residual(x0, model, samples)[:n_data].reshape(-1, 6)[:, 0] == FAILED_RESIDUAL)
    if failed.size:
        raise ConvergenceError(
            f"forward kinematics fails for {failed.size} sample(s), first {samples.label(int(failed[0]))}: its "
            "readings do not fit the nominal geometry near the measured pose. Fix: check that sample's readings "
            "and pose (units mm and degrees), or remove it")
    return x0


def _check_converged(fit: OptimizeResult, residual: FloatArray, n_data: int) -> None:
    if np.any(residual[:n_data] == FAILED_RESIDUAL):
        raise ConvergenceError("the fit ended where forward kinematics fails for some samples. Fix: remove "
                               "implausible samples, use --robust, or keep the prior on")
    if fit.status <= 0:
        raise ConvergenceError(f"identification did not converge: {fit.message}. Fix: keep the prior on, "
                               "add well-spread poses, or check the samples for outliers")


def _outliers(samples: SampleSet, data: FloatArray, weights: FloatArray) -> tuple[Outlier, ...]:
    """Samples beyond OUTLIER_SIGMA or down-weighted by the robust loss; data (N, 6) whitened, weights (6N,)."""
    norm = np.linalg.norm(data, axis=1)
    weight = weights.reshape(-1, 6).min(axis=1)
    return tuple(Outlier(int(i), samples.label(int(i)), float(norm[i]), float(weight[i]))
                 for i in np.flatnonzero((norm > OUTLIER_SIGMA) | (weight < 0.999)))


class _Fit(NamedTuple):
    """One MAP fit at a noise scale: the optimiser's result, all residual rows, Jacobian and robust weights."""

    result: OptimizeResult
    residual: FloatArray
    jacobian: FloatArray
    weights: FloatArray


def _fit(pm: ParameterModel, samples: SampleSet, x0: FloatArray, loss: Loss | None, max_evaluations: int) -> _Fit:
    from scipy.optimize import least_squares

    n_data = 6 * len(samples)
    result = least_squares(forward_residual, x0, jac=forward_jacobian, args=(pm, samples),
                           method="lm" if loss is None else "trf", x_scale=pm.scales(),
                           loss="linear" if loss is None else loss, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                           max_nfev=max_evaluations)
    if loss is None:  # MINPACK hands back the residual and the Jacobian at x: no second evaluation
        residual, jacobian = np.asarray(result.fun, dtype=np.float64), np.asarray(result.jac, dtype=np.float64)
    else:  # trf's jac is the loss-scaled one
        residual, jacobian = forward_residual(result.x, pm, samples), forward_jacobian(result.x, pm, samples)
    _check_converged(result, residual, n_data)
    return _Fit(result, residual, jacobian, row_weights(loss, residual, n_data))


def _scaled(samples: SampleSet, base: FloatArray, log_variance: float) -> SampleSet:
    return samples.with_covariances(base * math.exp(log_variance))


def _settle(pm: ParameterModel, samples: SampleSet, x0: FloatArray, loss: Loss | None, estimate: bool,
            max_evaluations: int) -> tuple[_Fit, SampleSet, NoiseStatistics, int, int]:
    """MAP fits alternated with the noise-scale update until ln s² settles (once when only checking)."""
    assert samples.covariances is not None
    base, n_data = samples.covariances, 6 * len(samples)
    prior = None if pm.prior_sigma is None else pm.prior_sigma[pm.mask]
    u, scaled, x, rounds, evaluations = 0.0, samples, x0, 0, 0
    while True:
        fit = _fit(pm, scaled, x, loss, max_evaluations)
        x, rounds, evaluations = fit.result.x, rounds + 1, evaluations + int(fit.result.nfev)
        w = fit.weights[:n_data]
        data = fit.jacobian[:n_data] * np.sqrt(w)[:, None]
        stats = update(float(np.sum(w * fit.residual[:n_data] ** 2)), float(np.sum(w)),
                       effective_parameters(data, prior), u)
        if not estimate or abs(stats.log_variance - u) < SETTLED or rounds >= MAX_ROUNDS:
            return fit, scaled, stats, rounds, evaluations
        u = stats.log_variance
        scaled = _scaled(samples, base, u)


def identify(nominal: Geometry, samples: SampleSet, model: ModelSpec = "48", prior: bool = True,
             robust: str | None = None, *, start: str = "inverse", ball_sigma_mm: float | None = None,
             noise: str = "auto", robust_threshold: float = 3.0, max_evaluations: int = 200) -> CalibrationResult:
    """Identify the free parameters (mm, dimensionless scale) from samples (mm, rad); see module docstring.

    model: "48", "42" or names/globs; prior: MAP toward nominal with the geometry's [tolerance] as 1σ;
    robust: None, "soft_l1" or "huber" (threshold in σ of the whitened residuals); start: "inverse" or "nominal";
    ball_sigma_mm: the CMM ball noise (mm) to start from when the samples carry no covariance (None: default);
    noise: "auto" (estimate the scale without sample covariances, check it with them), "estimate" or "fixed".
    Raises IdentifiabilityError (too few samples, rank-deficient subset) and ConvergenceError.
    """
    n_data = 6 * len(samples)
    loss: Loss | None = None if robust is None else robust_loss(robust, robust_threshold, n_data)
    if start not in STARTS:
        raise CalibrationError(f"unknown start {start!r}. Fix: use 'inverse' or 'nominal'")
    if noise not in NOISE_MODES:
        raise CalibrationError(f"unknown noise mode {noise!r}. Fix: use one of {', '.join(NOISE_MODES)}")
    pm = ParameterModel.build(nominal, model, prior)
    sigma_start = DEFAULT_BALL_SIGMA_MM if ball_sigma_mm is None else ball_sigma_mm
    samples, assumed = with_default_covariances(nominal, samples, sigma_start)
    check_identifiable(pm, samples)
    estimate = noise == "estimate" or (noise == "auto" and assumed)
    fit, samples, stats, rounds, evaluations = _settle(pm, samples, _start(pm, samples, start), loss, estimate,
                                                       max_evaluations)
    x, jac = fit.result.x, fit.jacobian
    weighted = jac * np.sqrt(fit.weights)[:, None]
    covariance = np.asarray(np.linalg.pinv(weighted.T @ weighted), dtype=np.float64)
    covariance = 0.5 * (covariance + covariance.T)  # pinv leaves a relative asymmetry of ~1e-6
    data = fit.residual[:n_data].reshape(-1, 6)
    name = nominal.name if nominal.name.endswith("-calibrated") else f"{nominal.name}-calibrated"
    noise_estimate = NoiseEstimate.from_statistics(stats, estimate, rounds, sigma_start if assumed else None,
                                                   ball_sigma_mm is not None or not assumed)
    carried = ParameterCovariance(model_label(model, pm.names), pm.names, covariance,
                                  noise_estimate.scale if estimate else None)
    return CalibrationResult(
        geometry=replace(pm.geometry(x, name=name), covariance=carried), nominal=nominal, names=pm.names, mask=pm.mask, estimates=x,
        nominal_values=pm.x0(), covariance=covariance, sigma=np.sqrt(np.maximum(np.diag(covariance), 0.0)),
        chi2=float(np.sum(data**2)), dof=n_data - pm.size, noise_assumed=assumed,
        noise=noise_estimate,
        observability=observability_of(jac[:n_data], pm.names, pm.units()),
        outliers=_outliers(samples, data, fit.weights[:n_data]), evaluations=evaluations,
        message=str(fit.result.message),
        settings={"model": model if isinstance(model, str) else list(pm.names), "prior": prior,
                  "robust": robust, "start": start, "samples": len(samples), "noise": noise},
    )


def model_label(model: ModelSpec, names: tuple[str, ...]) -> str:
    """The model as the geometry file names it: "42", "48", or the comma-separated free parameters."""
    if isinstance(model, str) and model.strip() in ("42", "48"):
        return model.strip()
    return ",".join(names)


def estimation_error(truth: Geometry, estimate: Geometry) -> FloatArray:
    """estimate − truth for all 48 parameters in mm-equivalents (scales × stroke span)."""
    return (parameter_vector(estimate) - parameter_vector(truth)) * parameter_units(truth)
