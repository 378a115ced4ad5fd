"""The noise scale of the pose covariances, estimated from the fit's own residuals.

The pose covariance C_k of every sample is taken as s²·C0_k: C0 from the samples themselves or from the
platform balls at the given (or default) ball noise, s² unknown. `identify` alternates the MAP fit at
s² with the update

    s² = χ²₀ / ν,   ν = 6N − γ,   γ = tr(A·(A + P⁻¹)⁻¹),   A = JᵀC⁻¹J

(χ²₀ the data residuals against C0, γ the parameters the data determine rather than the prior), until s²
settles. That fixed point is where the marginal likelihood (evidence) of s² is stationary for the
linearised model (MacKay 1992), so the alternation costs only a few warm-started LM fits and reuses
the analytic Jacobian. The given noise enters as a weak log-normal prior on s (1σ = a factor
NOISE_PRIOR_FACTOR), which only matters when ν is small: the scale cannot overfit a handful of samples.
The 95 % interval comes from the curvature in ln s² (≈ ν/2, the χ²_ν spread).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
NOISE_MODES = ("auto", "estimate", "fixed")
NOISE_PRIOR_FACTOR = 3.0  # users know their instrument's noise to about a factor of 3 (1σ)
SETTLED = 1e-3  # |Δ ln s²| that ends the alternation (0.05 % in s)
MAX_ROUNDS = 30
SCALE_LIMIT = 1e4  # s stays within 10⁻⁴…10⁴ of the stated noise (noiseless data would drive it to 0)
Z95 = 1.959964


class NoiseStatistics(NamedTuple):
    """One update: ln s² (relative to C0), its standard deviation, the residual dof ν and γ."""

    log_variance: float
    log_variance_sd: float
    dof: float
    determined: float


def effective_parameters(jacobian: FloatArray, prior_sigma: FloatArray | None) -> float:
    """γ = tr(A·(A + P⁻¹)⁻¹), A = JᵀJ of the whitened (m, n) data rows; n without a prior."""
    a = jacobian.T @ jacobian
    if prior_sigma is None:
        return float(np.linalg.matrix_rank(a))
    prior = np.diag(1.0 / np.asarray(prior_sigma, dtype=np.float64) ** 2)
    return float(a.shape[0] - np.trace(np.linalg.solve(a + prior, prior)))


def update(chi2: float, rows: float, determined: float, log_variance: float) -> NoiseStatistics:
    """The next ln s² from χ² (against the current covariances, already × e^-u), rows and γ at ln s² = u."""
    dof = max(rows - determined, 0.0)
    chi2_0 = chi2 * math.exp(log_variance)  # against C0
    tau2 = (2.0 * math.log(NOISE_PRIOR_FACTOR)) ** 2  # prior variance of ln s²
    limit = 2.0 * math.log(SCALE_LIMIT)
    if chi2_0 <= 0.0:  # noiseless data
        return NoiseStatistics(-limit, math.sqrt(tau2), dof, determined)
    # stationary point of -ν/2·u - χ²₀/2·e^-u - u²/(2τ²) in t = u - ln χ²₀; g rises and is concave, so Newton
    # from the left of the root (t = -ln ν when the data say "smaller") never overshoots
    w = math.log(chi2_0)
    t = min(-math.log(max(dof, 1.0)), -w)
    for _ in range(100):
        e = math.exp(min(-t, 700.0))
        step = (0.5 * dof - 0.5 * e + (t + w) / tau2) / (0.5 * e + 1.0 / tau2)
        t -= step
        if abs(step) < 1e-12:
            break
    curvature = 0.5 * math.exp(min(-t, 700.0)) + 1.0 / tau2
    return NoiseStatistics(min(max(t + w, -limit), limit), 1.0 / math.sqrt(curvature), dof, determined)


@dataclass(frozen=True)
class NoiseEstimate:
    """Scale s of the pose covariances the data support, its 95 % interval, and how it was used."""

    scale: float  # σ_true / σ_given (1 = as given)
    low: float
    high: float
    dof: float  # ν = 6N − γ behind the estimate
    determined: float  # γ: parameters the data determine (the rest come from the prior)
    applied: bool  # True: the fit used s²·C0; False: C0 as given, only checked
    rounds: int  # MAP fits behind the estimate
    start_ball_sigma_mm: float | None  # ball noise C0 was built from; None = the samples' own covariances
    stated: bool  # the start was stated (by the caller), not the default

    @classmethod
    def from_statistics(cls, stats: NoiseStatistics, applied: bool, rounds: int, ball_sigma_mm: float | None,
                        stated: bool) -> NoiseEstimate:
        """The estimate (σ factor) and its 95 % interval from an update in ln s²."""
        half = 0.5 * Z95 * stats.log_variance_sd
        centre = 0.5 * stats.log_variance
        return cls(math.exp(centre), math.exp(centre - half), math.exp(centre + half), stats.dof,
                   stats.determined, applied, rounds, ball_sigma_mm, stated)

    @property
    def ball_sigma_mm(self) -> float | None:
        """The estimated ball noise (mm) when C0 came from the balls, else None."""
        return None if self.start_ball_sigma_mm is None else self.start_ball_sigma_mm * self.scale

    @property
    def at_limit(self) -> bool:
        """True when the scale sits at SCALE_LIMIT (e.g. data that fit to numerical precision)."""
        return abs(math.log(self.scale)) >= math.log(SCALE_LIMIT) * (1 - 1e-9)

    @property
    def resolved(self) -> bool:
        """True when the data tell the estimate from the start (1 lies outside the 95 % interval)."""
        return not self.low <= 1.0 <= self.high
