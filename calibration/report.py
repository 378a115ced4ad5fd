"""Text and JSON reports of a `CalibrationResult`; the result itself stays a plain record.

`parameter_table` (name, nominal, identified, correction, ±σ), `summary` (fit quality, identifiability,
outliers) and `to_dict` (a JSON-ready report). mm for lengths; scales in ppm in text, dimensionless in JSON.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from calibration.identify import CalibrationResult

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
             + (" (pose noise assumed; ±σ scaled by it)" if result.noise_assumed else ""),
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
        "rank": obs.rank, "condition": obs.condition, "singular_values": obs.singular_values.tolist(),
        "least_observable": [{"singular_value": c.singular_value, "terms": [list(t) for t in c.terms]}
                             for c in obs.least_observable],
        "outliers": [vars(o) for o in result.outliers],
        "evaluations": result.evaluations, "message": result.message, "settings": result.settings,
    }
