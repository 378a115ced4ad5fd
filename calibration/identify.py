"""Parameter identification: the inverse (implicit) method for initial values, then forward Levenberg–Marquardt.

Inverse residual, per leg and sample: ‖R·a_i + p − b_i‖ − offset_i − (1 + scale_i)·s_i, divided by its
sigma from the pose covariance; it decouples per leg (six small fits).
Forward residual, per sample: U·(measured pose − FK(readings; parameters)) with UᵀU = C⁻¹ the
inverse pose covariance, so mm and rad are never added raw (paper eqs. 15–18 done as a weighted fit).
The analytic Jacobian is −U·J_G with J_G = `kinematics.error_jacobian`. With the prior on, rows
(θ − θ_nominal)/σ_tolerance are appended (MAP / Tikhonov toward nominal). Residuals are pure functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from calibration.errors import CalibrationError, ConvergenceError, IdentifiabilityError
from calibration.frames import pose_covariances
from calibration.model import ModelSpec, ParameterModel, parameter_units
from calibration.samples import SampleSet
from kinematics import (
    Geometry,
    error_jacobian,
    forward_kinematics_batch,
    inverse_kinematics,
    leg_jacobians,
    parameter_sigmas,
    parameter_vector,
    rotation_matrices,
)

FloatArray = NDArray[np.float64]
DEFAULT_BALL_SIGMA_MM = 0.01  # assumed CMM ball noise when samples carry no covariance
FAILED_RESIDUAL = 1e6  # whitened residual of a sample whose FK fails during the search
RANK_TOLERANCE = 1e-9  # singular value below this fraction of the largest (scaled) one = not identifiable
ROBUST_LOSSES = ("soft_l1", "huber")


def wrap_angles(angles: ArrayLike) -> FloatArray:
    """Angles (rad) wrapped to [-π, π)."""
    a = np.asarray(angles, dtype=np.float64)
    return (a + math.pi) % (2 * math.pi) - math.pi


def pose_difference(measured: ArrayLike, predicted: ArrayLike) -> FloatArray:
    """measured − predicted (N, 6) in mm and rad, angles wrapped."""
    d = np.asarray(measured, dtype=np.float64) - np.asarray(predicted, dtype=np.float64)
    d[..., 3:] = wrap_angles(d[..., 3:])
    return d


def _prior_rows(x: FloatArray, model: ParameterModel) -> FloatArray:
    if model.prior_sigma is None:
        return np.empty(0)
    sigma = model.prior_sigma[model.mask]
    return (x - model.x0()) / sigma


def forward_residual(x: ArrayLike, model: ParameterModel, samples: SampleSet) -> FloatArray:
    """Whitened pose residuals (6N,) [+ prior rows (n,)] of the forward method; failed FK -> FAILED_RESIDUAL."""
    xv = np.asarray(x, dtype=np.float64)
    geometry = model.geometry(xv)
    fk = forward_kinematics_batch(geometry, samples.readings, samples.poses)
    error = pose_difference(samples.poses, fk.poses)
    error[~fk.ok] = 0.0
    data = np.einsum("nij,nj->ni", samples.whitening, error)
    data[~fk.ok] = FAILED_RESIDUAL
    return np.concatenate([data.reshape(-1), _prior_rows(xv, model)])


def forward_jacobian(x: ArrayLike, model: ParameterModel, samples: SampleSet) -> FloatArray:
    """Jacobian (6N [+ n], n) of `forward_residual`: −U·J_G on the free columns, 1/σ on the prior rows."""
    xv = np.asarray(x, dtype=np.float64)
    geometry = model.geometry(xv)
    fk = forward_kinematics_batch(geometry, samples.readings, samples.poses)
    poses = np.where(fk.ok[:, None], fk.poses, samples.poses)
    jg = error_jacobian(geometry, poses, samples.readings)[:, :, model.mask]
    data = -np.einsum("nij,njk->nik", samples.whitening, jg)
    data[~fk.ok] = 0.0
    rows = [data.reshape(-1, model.size)]
    if model.prior_sigma is not None:
        rows.append(np.diag(1.0 / model.prior_sigma[model.mask]))
    return np.concatenate(rows, axis=0)


def leg_residual_sigmas(geometry: Geometry, samples: SampleSet) -> FloatArray:
    """Sigma (N, 6) mm of each implicit leg residual, from the pose covariance through d(length)/d(pose)."""
    if samples.covariances is None:
        raise CalibrationError("leg residual sigmas need pose covariances")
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
    return np.concatenate([g.reshape(-1), _prior_rows(xv, model)])


def _inverse_leg_fit(model: ParameterModel, samples: SampleSet, sigmas: FloatArray, leg: int,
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
        g = np.linalg.norm(legv, axis=1) - p[6] - (1.0 + p[7]) * s
        out = g * w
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
        vector = _inverse_leg_fit(model, samples, sigmas, leg, vector)
    return vector[model.mask]


@dataclass(frozen=True)
class Combination:
    """A direction in parameter space (unit vector in mm-equivalents) and its scaled singular value."""

    singular_value: float
    terms: tuple[tuple[str, float], ...]  # (name, coefficient), largest first

    def describe(self, count: int = 4) -> str:
        """'0.71·leg1.offset − 0.70·leg1.scale' with the `count` largest terms."""
        parts = [f"{'-' if c < 0 else '+'} {abs(c):.2f}·{n}" for n, c in self.terms[:count]]
        text = " ".join(parts)
        return text[2:] if text.startswith("+ ") else "-" + text[2:]


@dataclass(frozen=True)
class Outlier:
    """A sample whose whitened residual norm is large, with its robust weight (1 = not down-weighted)."""

    index: int
    label: str
    residual_sigma: float
    weight: float


@dataclass(frozen=True)
class Observability:
    """Singular values of the whitened, column-scaled data Jacobian; rank, condition, weakest combinations."""

    singular_values: FloatArray
    rank: int
    condition: float
    least_observable: tuple[Combination, ...]


def observability_of(jacobian: FloatArray, names: tuple[str, ...], units: FloatArray,
                     count: int = 3) -> Observability:
    """Rank, condition and the `count` least observable combinations of a whitened (m, n) Jacobian."""
    scaled = jacobian / units  # columns per mm-equivalent
    if scaled.shape[0] > scaled.shape[1]:
        scaled = np.asarray(np.linalg.qr(scaled, mode="r"), dtype=np.float64)  # same σ and right vectors, cheaper
    _, s, vt = np.linalg.svd(scaled, full_matrices=False)
    rank = int(np.sum(s > RANK_TOLERANCE * s[0])) if s.size and s[0] > 0 else 0
    condition = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    combos = []
    for k in range(len(s) - 1, max(len(s) - 1 - count, -1), -1):
        v = vt[k]
        order = np.argsort(-np.abs(v))
        sign = 1.0 if v[order[0]] >= 0 else -1.0
        combos.append(Combination(float(s[k]), tuple((names[j], float(sign * v[j])) for j in order
                                                     if abs(v[j]) > 0.05)))
    return Observability(s, rank, condition, tuple(combos))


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
    noise_assumed: bool  # covariances came from DEFAULT/assumed ball noise; covariance scaled by reduced chi²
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
        """χ²/(6N − n): near 1 when the pose covariances describe the noise."""
        return self.chi2 / max(self.dof, 1)

    def parameter_table(self) -> str:
        """Text table: name, nominal, identified, correction and ±σ (mm; scales in ppm)."""
        lines = [f"{'parameter':<18}{'nominal':>14}{'identified':>14}{'correction':>13}{'±σ':>11}"]
        for name, nom, est, sig in zip(self.names, self.nominal_values, self.estimates, self.sigma, strict=True):
            if name.endswith(".scale"):
                lines.append(f"{name:<18}{nom * 1e6:>11.1f}ppm{est * 1e6:>11.1f}ppm{(est - nom) * 1e6:>10.1f}ppm"
                             f"{sig * 1e6:>8.1f}ppm")
            else:
                lines.append(f"{name:<18}{nom:>14.4f}{est:>14.4f}{est - nom:>13.4f}{sig:>11.4f}")
        return "\n".join(lines)

    def summary(self) -> str:
        """Fit quality, identifiability and outlier lines for the CLI."""
        obs = self.observability
        lines = [f"model: {len(self.names)} parameters, prior {'on' if self.settings.get('prior') else 'off'}, "
                 f"loss {self.settings.get('robust') or 'linear'}; {self.evaluations} evaluations; {self.message}",
                 f"chi²/dof = {self.chi2:.4g}/{self.dof} = {self.reduced_chi2:.3g}"
                 + (" (pose noise assumed; ±σ scaled by it)" if self.noise_assumed else ""),
                 f"rank {obs.rank} of {len(self.names)}, condition {obs.condition:.4g} (columns in mm-equivalents)"]
        for combo in obs.least_observable:
            lines.append(f"  weakly observable (σ_s {combo.singular_value:.3g}): {combo.describe()}")
        down = [o for o in self.outliers if o.weight < 1.0]
        worst = sorted(self.outliers, key=lambda o: -o.residual_sigma)
        for o in worst[:10]:
            state = f"down-weighted to {o.weight:.2f}" if o.weight < 1.0 else "not down-weighted"
            lines.append(f"  outlier: {o.label}: residual {o.residual_sigma:.2f} σ, {state}")
        if len(worst) > 10:
            lines.append(f"  ... and {len(worst) - 10} more samples beyond 4.74 σ (see the JSON report)")
        if not self.outliers:
            lines.append("outliers: none")
        elif down:
            lines.append(f"{len(down)} sample(s) down-weighted by the robust loss")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (mm; scales dimensionless)."""
        obs = self.observability
        return {
            "names": list(self.names),
            "nominal": self.nominal_values.tolist(),
            "estimates": self.estimates.tolist(),
            "corrections": self.corrections.tolist(),
            "sigma": self.sigma.tolist(),
            "covariance": self.covariance.tolist(),
            "chi2": self.chi2, "dof": self.dof, "reduced_chi2": self.reduced_chi2,
            "noise_assumed": self.noise_assumed,
            "rank": obs.rank, "condition": obs.condition, "singular_values": obs.singular_values.tolist(),
            "least_observable": [{"singular_value": c.singular_value, "terms": [list(t) for t in c.terms]}
                                 for c in obs.least_observable],
            "outliers": [vars(o) for o in self.outliers],
            "evaluations": self.evaluations, "message": self.message, "settings": self.settings,
        }


def _robust_loss(kind: str, threshold: float, n_data: int) -> Any:
    """scipy loss callable: soft_l1/huber on the first n_data residuals (in σ), plain squares on prior rows."""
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


def check_identifiable(model: ParameterModel, samples: SampleSet) -> Observability:
    """Raise IdentifiabilityError for too few samples or a rank-deficient data Jacobian; else its figures."""
    n, count = model.size, len(samples)
    if 6 * count < n:
        need = math.ceil(n / 6)
        raise IdentifiabilityError(
            f"{count} samples give {6 * count} equations for {n} parameters; need at least {need} samples "
            f"(in practice 5-10x more, well spread). Fix: measure more poses or choose a smaller --model")
    jg = error_jacobian(model.nominal, samples.poses, samples.readings)[:, :, model.mask]
    jac = np.einsum("nij,njk->nik", samples.whitening, jg).reshape(-1, n)
    obs = observability_of(jac, model.names, model.units(), count=max(1, n - 0))
    if obs.rank < n:
        deficient = obs.least_observable[: n - obs.rank]
        described = "; ".join(c.describe(6) for c in deficient)
        raise IdentifiabilityError(
            f"the samples cannot identify {n - obs.rank} combination(s) of the {n} chosen parameters "
            f"(rank {obs.rank}): {described} does not change any measured pose. Fix: add poses that move "
            "these legs over more of their stroke and workspace, or drop those parameters from --model")
    return Observability(obs.singular_values, obs.rank, obs.condition, obs.least_observable[:3])


def with_default_covariances(nominal: Geometry, samples: SampleSet,
                             ball_sigma_mm: float = DEFAULT_BALL_SIGMA_MM) -> tuple[SampleSet, bool]:
    """Samples with pose covariances: their own, or the ball-fit covariance for noise σ (mm); True if assumed."""
    if samples.covariances is not None:
        return samples, False
    return samples.with_covariances(pose_covariances(nominal.balls_platform, samples.poses, ball_sigma_mm)), True


def identify(nominal: Geometry, samples: SampleSet, model: ModelSpec = "48", prior: bool = True,
             robust: str | None = None, *, start: str = "inverse", ball_sigma_mm: float = DEFAULT_BALL_SIGMA_MM,
             robust_threshold: float = 3.0, max_evaluations: int = 200) -> CalibrationResult:
    """Identify the free parameters (mm, dimensionless scale) from samples (mm, rad); see module docstring.

    model: "48", "42" or names/globs; prior: MAP toward nominal with the geometry's [tolerance] as 1σ;
    robust: None, "soft_l1" or "huber" (threshold in σ of the whitened residuals); start: "inverse" or "nominal".
    Raises IdentifiabilityError (too few samples, rank-deficient subset) and ConvergenceError.
    """
    if robust is not None and robust not in ROBUST_LOSSES:
        raise CalibrationError(f"unknown robust loss {robust!r}. Fix: use one of {', '.join(ROBUST_LOSSES)} or none")
    if start not in ("inverse", "nominal"):
        raise CalibrationError(f"unknown start {start!r}. Fix: use 'inverse' or 'nominal'")
    pm = ParameterModel.build(nominal, model, prior)
    samples, assumed = with_default_covariances(nominal, samples, ball_sigma_mm)
    check_identifiable(pm, samples)
    n, n_data = pm.size, 6 * len(samples)
    x0 = inverse_identify(pm, samples) if start == "inverse" else pm.x0()
    first = forward_residual(x0, pm, samples)
    if np.any(first[:n_data] == FAILED_RESIDUAL) and start == "inverse":
        x0 = pm.x0()
        first = forward_residual(x0, pm, samples)
    failed = np.flatnonzero(first[:n_data].reshape(-1, 6)[:, 0] == FAILED_RESIDUAL)
    if failed.size:
        raise ConvergenceError(
            f"forward kinematics fails for {failed.size} sample(s), first {samples.label(int(failed[0]))}: its "
            "readings do not fit the nominal geometry near the measured pose. Fix: check that sample's readings "
            "and pose (units mm and degrees), or remove it")
    loss: Any = "linear" if robust is None else _robust_loss(robust, robust_threshold, n_data)
    method = "lm" if robust is None and first.size >= n else "trf"
    result = least_squares(forward_residual, x0, jac=forward_jacobian, args=(pm, samples), method=method,
                           x_scale=pm.scales(), loss=loss, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                           max_nfev=max_evaluations)
    x = result.x
    residual = forward_residual(x, pm, samples)
    if np.any(residual[:n_data] == FAILED_RESIDUAL):
        raise ConvergenceError("the fit ended where forward kinematics fails for some samples. Fix: remove "
                               "implausible samples, use --robust, or keep the prior on")
    if result.status <= 0:
        raise ConvergenceError(f"identification did not converge: {result.message}. Fix: keep the prior on, "
                               "add well-spread poses, or check the samples for outliers")
    jac = forward_jacobian(x, pm, samples)
    data_res = residual[:n_data].reshape(-1, 6)
    weights = np.ones(n_data)
    if robust is not None:
        weights = loss(residual**2)[1][:n_data]
    jw = jac * np.sqrt(np.concatenate([weights, np.ones(jac.shape[0] - n_data)]))[:, None]
    covariance = np.linalg.pinv(jw.T @ jw)
    chi2 = float(np.sum(data_res**2))
    dof = n_data - n
    if assumed and dof > 0:
        covariance = covariance * max(chi2 / dof, 1e-12)
    sample_norm = np.linalg.norm(data_res, axis=1)
    sample_weight = weights.reshape(-1, 6).min(axis=1)
    threshold = math.sqrt(22.458)  # chi² 6 dof at 99.9 %: a sample this far out is reported
    outliers = tuple(
        Outlier(int(i), samples.label(int(i)), float(sample_norm[i]), float(sample_weight[i]))
        for i in np.flatnonzero((sample_norm > threshold) | (sample_weight < 0.999)))
    obs = observability_of(jac[:n_data], pm.names, pm.units())
    geometry = pm.geometry(x, name=f"{nominal.name}-calibrated" if not nominal.name.endswith("-calibrated")
                           else nominal.name)
    return CalibrationResult(
        geometry=geometry, nominal=nominal, names=pm.names, mask=pm.mask, estimates=x,
        nominal_values=pm.x0(), covariance=covariance, sigma=np.sqrt(np.maximum(np.diag(covariance), 0.0)),
        chi2=chi2, dof=dof, noise_assumed=assumed, observability=obs, outliers=outliers,
        evaluations=int(result.nfev), message=str(result.message),
        settings={"model": model if isinstance(model, str) else list(pm.names), "prior": prior,
                  "robust": robust, "start": start, "samples": len(samples)},
    )


def estimation_error(truth: Geometry, estimate: Geometry) -> FloatArray:
    """estimate − truth for all 48 parameters in mm-equivalents (scales × stroke span)."""
    return (parameter_vector(estimate) - parameter_vector(truth)) * parameter_units(truth)
