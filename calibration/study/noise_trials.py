"""Does the identification reach the Cramér–Rao floor when the CMM noise is mis-stated? (the noise-scale check)

Per rig, model and trial: a truth drawn from the geometry's own tolerance prior (the model's parameters
only), `poses` random poses, CMM noise σ on every ball coordinate, samples without covariance (as a CSV
carries them), identified with the ball noise stated as factor·σ. The pose error at fresh validation
poses is divided by the Bayesian Cramér–Rao floor for the true σ. The oracle (the true covariances, noise
fixed) is fitted on the same samples, so that a comparison with it needs far fewer trials than one with
the floor.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from calibration import (
    SampleSet,
    cramer_rao,
    identify,
    model_mask,
    pose_covariances,
    pose_errors,
    random_poses,
    rotation_angles,
    simulate_samples,
)
from kinematics import Geometry, geometry_from_vector, parameter_sigmas, parameter_vector, readings_from_poses

FloatArray = NDArray[np.float64]
FACTORS = (1.0, 10.0, 0.1)  # stated ball noise / true ball noise


def prior_truth(nominal: Geometry, rng: np.random.Generator, model: str = "48") -> Geometry:
    """A true geometry drawn from the nominal's tolerance prior, on the model's parameters only."""
    deviation = rng.normal(0.0, parameter_sigmas(nominal)) * model_mask(model)
    return geometry_from_vector(nominal, parameter_vector(nominal) + deviation, "truth")


class NoiseRow(NamedTuple):
    """Per-trial squared pose errors (mm², rad²) of one statement and of the oracle, the floor, the σ estimates."""

    rig: str
    model: str
    noise_mm: float
    factor: float
    mode: str  # identify's noise mode: "auto" (estimate) or "fixed" (the stated value as a verdict)
    position_sq: FloatArray  # (trials,) mean over validation poses of ‖δp‖²
    orientation_sq: FloatArray  # (trials,) mean of the rotation angle²
    oracle_position_sq: FloatArray
    oracle_orientation_sq: FloatArray
    estimated_sigma_mm: FloatArray  # (trials,) the ball noise the fit estimated (NaN when fixed)
    floor_position_mm: float
    floor_orientation_rad: float

    def ratios(self) -> tuple[float, float]:
        """Median over trials of the rms position and orientation error / Cramér–Rao floor."""
        return (float(np.median(np.sqrt(self.position_sq))) / self.floor_position_mm,
                float(np.median(np.sqrt(self.orientation_sq))) / self.floor_orientation_rad)

    def paired_ratios(self) -> tuple[float, float]:
        """rms error / floor by the oracle control variate: √(floor² + mean(sq − oracle sq)) / floor."""
        fp, fo = self.floor_position_mm, self.floor_orientation_rad
        pos = fp**2 + float(np.mean(self.position_sq - self.oracle_position_sq))
        ori = fo**2 + float(np.mean(self.orientation_sq - self.oracle_orientation_sq))
        return float(np.sqrt(max(pos, 0.0))) / fp, float(np.sqrt(max(ori, 0.0))) / fo


def _squares(geometry: Geometry, truth: Geometry, validation: FloatArray) -> tuple[float, float]:
    errors = pose_errors(geometry, readings_from_poses(truth, validation), validation)
    return float(np.mean(np.sum(errors[:, :3] ** 2, axis=1))), float(np.mean(rotation_angles(errors, validation) ** 2))


def run_noise_trials(nominal: Geometry, noise_mm: float, models: Sequence[str] = ("42", "48"),
                     factors: Sequence[float] = FACTORS, modes: Sequence[str] = ("auto",), trials: int = 10,
                     poses: int = 120, validation: int = 200, seed: int = 0) -> list[NoiseRow]:
    """One row per (model, mode, factor): `trials` seeded trials on the same poses; see module docstring."""
    calibration = random_poses(nominal, poses, np.random.default_rng([seed, 1]))
    checks = random_poses(nominal, validation, np.random.default_rng([seed, 2]))
    true_cov = pose_covariances(nominal.balls_platform, calibration, noise_mm)
    rows = []
    for model in models:
        floor = cramer_rao(nominal, calibration, true_cov, checks, model, parameter_sigmas(nominal))
        cells: dict[tuple[str, float], tuple[list[float], list[float], list[float]]] = {
            (mode, f): ([], [], []) for mode in modes for f in factors}
        oracle: list[tuple[float, float]] = []
        for trial in range(trials):
            rng = np.random.default_rng([seed, 3, int(model_mask(model).sum()), trial])
            truth = prior_truth(nominal, rng, model)
            measured = simulate_samples(truth, calibration, noise_mm, rng)
            bare = SampleSet(measured.readings, measured.poses)
            oracle.append(_squares(identify(nominal, measured, model, noise="fixed").geometry, truth, checks))
            for (mode, f), (pos, ori, est) in cells.items():
                result = identify(nominal, bare, model, ball_sigma_mm=f * noise_mm, noise=mode)
                p, o = _squares(result.geometry, truth, checks)
                pos.append(p)
                ori.append(o)
                sigma = result.noise.ball_sigma_mm
                est.append(sigma if sigma is not None and result.noise.applied else np.nan)
        op, oo = (np.array(v) for v in zip(*oracle, strict=True))
        for (mode, f), (pos, ori, est) in cells.items():
            rows.append(NoiseRow(nominal.name, model, noise_mm, f, mode, np.array(pos), np.array(ori), op, oo,
                                 np.array(est, dtype=np.float64), floor.position_mm,
                                 float(np.radians(floor.orientation_deg))))
    return rows


def noise_table(rows: Sequence[NoiseRow]) -> str:
    """Markdown: rig, model, noise, stated/true, mode, median position and orientation error / floor, σ estimate."""
    lines = ["| rig | model | ball noise (µm) | stated / true | noise | position / floor | orientation / floor "
             "| estimated / true σ |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pos, ori = r.ratios()
        est = np.nanmedian(r.estimated_sigma_mm) / r.noise_mm if np.isfinite(r.estimated_sigma_mm).any() else np.nan
        lines.append(f"| {r.rig} | {r.model} | {r.noise_mm * 1000:g} | {r.factor:g} | "
                     f"{'estimated' if r.mode != 'fixed' else 'as stated'} | {pos:.2f} | {ori:.2f} | "
                     + ("–" if np.isnan(est) else f"{est:.3f}") + " |")
    return "\n".join(lines)
