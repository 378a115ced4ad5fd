"""Text and JSON reports of a `CalibrationResult`; the result itself stays a plain record.

`parameter_table` (name, nominal, identified, correction, ±σ), `summary` (fit quality, identifiability,
outliers) and `to_dict` (a JSON-ready report). mm for lengths; scales in ppm in text, dimensionless in JSON.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from calibration.noise import SCALE_LIMIT

if TYPE_CHECKING:
    from calibration.identify import CalibrationResult
    from calibration.noise import NoiseEstimate

MAX_LISTED_OUTLIERS = 10


def parameter_table(result: CalibrationResult) -> str:
    """Text table: name, nominal, identified, correction and ±σ (mm; scales in ppm)."""
    lines = [f"{'parameter':<18}{'nominal':>14}{'identified':>14}{'correction':>13}{'±σ':>11}"]
    for name, nom, est, sig in zip(result.names, result.nominal_values, result.estimates, result.sigma, strict=True):
        if name.endswith(".scale"):
            lines.append(f"{name:<18}{nom * 1e6:>11.1f}ppm{est * 1e6:>11.1f}ppm{(est - nom) * 1e6:>10.1f}ppm"
                         f"{sig * 1e6:>8.1f}ppm")
        else:
            lines.append(f"{name:<18}{nom:>14.4f}{est:>14.4f}{est - nom:>13.4f}{sig:>11.4f}")
    return "\n".join(lines)


def summary(result: CalibrationResult) -> str:
    """Fit quality, identifiability and outlier lines for the CLI."""
    obs, settings = result.observability, result.settings
    lines = [f"model: {len(result.names)} parameters, prior {'on' if settings.get('prior') else 'off'}, "
             f"loss {settings.get('robust') or 'linear'}; {result.evaluations} evaluations; {result.message}",
             f"chi²/dof = {result.chi2:.4g}/{result.dof} = {result.reduced_chi2:.3g}"
             + (" (against the estimated noise)" if result.noise.applied else ""),
             *noise_lines(result.noise),
             f"rank {obs.rank} of {len(result.names)}, condition {obs.condition:.4g} (columns in mm-equivalents)"]
    for combo in obs.least_observable:
        lines.append(f"  weakly observable (σ_s {combo.singular_value:.3g}): {combo.describe()}")
    worst = sorted(result.outliers, key=lambda o: -o.residual_sigma)
    for o in worst[:MAX_LISTED_OUTLIERS]:
        state = f"down-weighted to {o.weight:.2f}" if o.weight < 1.0 else "not down-weighted"
        lines.append(f"  outlier: {o.label}: residual {o.residual_sigma:.2f} σ, {state}")
    if len(worst) > MAX_LISTED_OUTLIERS:
        lines.append(f"  ... and {len(worst) - MAX_LISTED_OUTLIERS} more samples beyond 4.74 σ (see the JSON report)")
    down = [o for o in result.outliers if o.weight < 1.0]
    if not result.outliers:
        lines.append("outliers: none")
    elif down:
        lines.append(f"{len(down)} sample(s) down-weighted by the robust loss")
    return "\n".join(lines)


def noise_lines(noise: NoiseEstimate) -> list[str]:
    """The noise estimate with its 95 % interval and dof, and a warning when the data resolve a different value."""
    dof = f"95 %, {noise.dof:.0f} dof, {noise.determined:.1f} parameters from the data"
    start = noise.start_ball_sigma_mm
    if start is not None:
        lines = [f"ball noise {_um(start * noise.scale)} estimated from the residuals ({_um(start * noise.low)} – "
                 f"{_um(start * noise.high)}, {dof}); "
                 + (f"started from {_um(start)}" if noise.applied else f"the fit kept {_um(start)} (noise fixed)")
                 + ("" if noise.stated else " (the default)")
                 + (f"; at the {SCALE_LIMIT:g}× limit of the scale" if noise.at_limit else "")]
        if noise.resolved and noise.stated:
            lines.append(f"warning: the data put the ball noise at {noise.scale:.3g}× the given {_um(start)}, outside "
                         "their 95 % interval; " + ("the fit used the estimate" if noise.applied
                                                    else "the fit kept the given value"))
        return lines
    lines = [f"pose covariances: the residuals put their scale at {noise.scale:.3g} ({noise.low:.3g} – "
             f"{noise.high:.3g}, {dof})"]
    if noise.resolved:
        lines.append(f"warning: the data put the noise at {noise.scale:.3g}× the samples' own pose covariances (σ "
                     "ratio, outside its 95 % interval): they misstate the noise, or the model cannot follow the data; "
                     + ("the fit scaled them" if noise.applied else "the fit kept them. Fix: check how they were "
                        "made and try the 48 model, or let the fit scale them (noise='estimate', --noise estimate)"))
    return lines


def _um(mm: float) -> str:
    return f"{mm * 1000:.3g} µm" if mm < 0.1 else f"{mm:.4g} mm"


def to_dict(result: CalibrationResult) -> dict[str, Any]:
    """A JSON-ready report (mm; scales dimensionless)."""
    obs = result.observability
    return {
        "names": list(result.names),
        "nominal": result.nominal_values.tolist(),
        "estimates": result.estimates.tolist(),
        "corrections": result.corrections.tolist(),
        "sigma": result.sigma.tolist(),
        "covariance": result.covariance.tolist(),
        "chi2": result.chi2, "dof": result.dof, "reduced_chi2": result.reduced_chi2,
        "noise_assumed": result.noise_assumed,
        "noise": {**vars(result.noise), "ball_sigma_mm": result.noise.ball_sigma_mm,
                  "resolved": result.noise.resolved},
        "rank": obs.rank, "condition": obs.condition, "singular_values": obs.singular_values.tolist(),
        "least_observable": [{"singular_value": c.singular_value, "terms": [list(t) for t in c.terms]}
                             for c in obs.least_observable],
        "outliers": [vars(o) for o in result.outliers],
        "evaluations": result.evaluations, "message": result.message, "settings": result.settings,
    }
