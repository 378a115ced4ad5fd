"""Validation: pose errors of a geometry, k-fold cross-validation in the paper's Table 4/5 layout,
and the Cramér–Rao prediction of the pose error after calibration.

A pose error is FK(geometry; readings) − pose: what the controller would believe minus where the
platform is (measured, or true in simulation). Cross-validation identifies on k − 1 folds and
evaluates on the held-out fold, so the figures include no fitting of the test samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from calibration.identify import identify
from calibration.model import ModelSpec, model_mask
from calibration.residuals import fk_settings, pose_difference
from calibration.samples import SampleSet
from kinematics import Geometry, error_jacobian, forward_kinematics_batch, readings_from_poses

FloatArray = NDArray[np.float64]


def pose_errors(geometry: Geometry, readings: ArrayLike, poses: ArrayLike) -> FloatArray:
    """FK(readings) − poses (N, 6) in mm and rad; rows where FK fails are NaN."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    fk = forward_kinematics_batch(geometry, readings, p, fk_settings(geometry))
    errors = pose_difference(fk.poses, p)
    errors[~fk.ok] = np.nan
    return errors


def rotation_angles(errors: ArrayLike, poses: ArrayLike) -> FloatArray:
    """Small rotation angle (N,) rad of roll/pitch/yaw errors at poses: ‖E(θ)·δθ‖ with E the Euler-rate map."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1, 6)[:, 3:]
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    omega = _euler_rate_map(p) @ e[:, :, None]
    out: FloatArray = np.linalg.norm(omega[:, :, 0], axis=1)
    return out


def _euler_rate_map(poses: FloatArray) -> FloatArray:
    cp, sp = np.cos(poses[:, 4]), np.sin(poses[:, 4])
    cy, sy = np.cos(poses[:, 5]), np.sin(poses[:, 5])
    zero, one = np.zeros_like(cp), np.ones_like(cp)
    return np.stack([np.stack([cy * cp, -sy, zero], 1), np.stack([sy * cp, cy, zero], 1),
                     np.stack([-sp, zero, one], 1)], axis=1)


class ErrorRow(NamedTuple):
    """RMS pose error per axis: position x, y, z in mm and roll, pitch, yaw in degrees; N samples used."""

    label: str
    position: FloatArray  # (3,) mm
    orientation: FloatArray  # (3,) deg
    samples: int

    @property
    def position_sum(self) -> float:
        """ΣRMS_p in mm (the paper's summary figure)."""
        return float(np.sum(self.position))

    @property
    def orientation_sum(self) -> float:
        """ΣRMS_o in degrees."""
        return float(np.sum(self.orientation))


def error_row(label: str, errors: ArrayLike) -> ErrorRow:
    """RMS per axis of (N, 6) pose errors in mm and rad (NaN rows skipped); orientation reported in degrees."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1, 6)
    e = e[np.all(np.isfinite(e), axis=1)]
    if e.size == 0:
        nan = np.full(3, np.nan)
        return ErrorRow(label, nan, nan, 0)
    rms = np.sqrt(np.mean(e**2, axis=0))
    return ErrorRow(label, rms[:3], np.degrees(rms[3:]), len(e))


def improvement(before: float, after: float) -> float:
    """Improvement in % from before to after (100 · (1 − after/before))."""
    return 100.0 * (1.0 - after / before) if before > 0 else math.nan


@dataclass(frozen=True)
class ValidationReport:
    """k-fold pose errors: the nominal row first, then one row per model; FK failures counted."""

    rows: tuple[ErrorRow, ...]
    folds: int
    failures: dict[str, int] = field(default_factory=dict)
    title: str = ""  # default: the cross-validation heading

    def table(self) -> str:
        """The report in the paper's Table 4/5 layout (mm and degrees), improvement in %."""
        head = (f"{'':<26}{'RMS_p x':>9}{'y':>9}{'z':>9}{'ΣRMS_p':>10}   {'RMS_o roll':>10}{'pitch':>9}"
                f"{'yaw':>9}{'ΣRMS_o':>10}")
        lines = [self.title or f"cross-validated pose error ({self.folds}-fold; mm, degrees)", head]

        def fmt(label: str, p: ArrayLike, ps: float, o: ArrayLike, os_: float, digits: int) -> str:
            p, o = np.asarray(p), np.asarray(o)
            return (f"{label:<26}" + "".join(f"{v:>9.{digits}f}" for v in p) + f"{ps:>10.{digits}f}   "
                    + f"{o[0]:>10.{digits}f}" + "".join(f"{v:>9.{digits}f}" for v in o[1:]) + f"{os_:>10.{digits}f}")

        nominal = self.rows[0]
        lines.append(fmt("nominal parameters", nominal.position, nominal.position_sum, nominal.orientation,
                         nominal.orientation_sum, 4))
        for row in self.rows[1:]:
            lines.append(fmt(f"estimated ({row.label})", row.position, row.position_sum, row.orientation,
                             row.orientation_sum, 4))
            lines.append(fmt("  improvement %",
                             [improvement(b, a) for b, a in zip(nominal.position, row.position, strict=True)],
                             improvement(nominal.position_sum, row.position_sum),
                             [improvement(b, a) for b, a in zip(nominal.orientation, row.orientation, strict=True)],
                             improvement(nominal.orientation_sum, row.orientation_sum), 2))
        if any(self.failures.values()):
            lines.append("FK failed on held-out samples: " + ", ".join(f"{k}: {v}" for k, v in self.failures.items()))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready rows (mm, degrees)."""
        return {"folds": self.folds, "failures": self.failures,
                "rows": [{"label": r.label, "rms_position_mm": r.position.tolist(),
                          "rms_orientation_deg": r.orientation.tolist(), "sum_position_mm": r.position_sum,
                          "sum_orientation_deg": r.orientation_sum, "samples": r.samples} for r in self.rows]}


def fold_indices(count: int, folds: int, seed: int = 0) -> list[NDArray[np.int64]]:
    """Held-out index sets of a shuffled k-fold split of `count` samples."""
    if folds < 2:
        raise CalibrationError(f"cross-validation needs at least 2 folds, got {folds}")
    folds = min(folds, count)
    order = np.random.default_rng(seed).permutation(count)
    return [np.sort(part) for part in np.array_split(order, folds)]


def cross_validate(nominal: Geometry, samples: SampleSet, models: Sequence[ModelSpec] = ("42", "48"),
                   folds: int = 5, prior: bool = True, robust: str | None = None, seed: int = 0,
                   ball_sigma_mm: float | None = None, noise: str = "auto") -> ValidationReport:
    """k-fold pose errors (Table 4/5 layout) of the nominal geometry and of each model identified on the rest."""
    parts = fold_indices(len(samples), folds, seed)
    labels = [m if isinstance(m, str) and m in ("42", "48") else "custom" for m in models]
    labels = [f"{lab} parameters" if lab != "custom" else f"{int(model_mask(m).sum())} parameters"
              for lab, m in zip(labels, models, strict=True)]
    held_errors: dict[str, list[FloatArray]] = {"nominal": [], **{lab: [] for lab in labels}}
    for held in parts:
        train = np.setdiff1d(np.arange(len(samples)), held)
        test = samples.subset(held)
        held_errors["nominal"].append(pose_errors(nominal, test.readings, test.poses))
        for label, model in zip(labels, models, strict=True):
            result = identify(nominal, samples.subset(train), model, prior, robust, ball_sigma_mm=ball_sigma_mm,
                              noise=noise)
            held_errors[label].append(pose_errors(result.geometry, test.readings, test.poses))
    rows = []
    failures = {}
    for label, chunks in held_errors.items():
        errors = np.concatenate(chunks)
        failures[label] = int(np.sum(~np.all(np.isfinite(errors), axis=1)))
        rows.append(error_row("nominal" if label == "nominal" else label, errors))
    return ValidationReport(tuple(rows), len(parts), failures)


class CramerRao(NamedTuple):
    """Predicted rms pose error after calibration: position (mm, norm) and orientation (deg, angle)."""

    position_mm: float
    orientation_deg: float
    covariance: FloatArray  # (n, n) parameter covariance bound


def cramer_rao(geometry: Geometry, poses: ArrayLike, covariances: ArrayLike, validation_poses: ArrayLike,
               model: ModelSpec = "48", prior_sigma: ArrayLike | None = None) -> CramerRao:
    """Cramér–Rao floor of the rms pose error at validation poses (mm, rad in; mm and deg out).

    C = (Σ J_kᵀ C_k⁻¹ J_k + P⁻¹)⁻¹ with J_k = J_G at the calibration poses and P the prior (Bayesian bound
    when given, the classic bound when None); the error at a pose v is J_G(v)·δθ, so E‖δp‖² = tr(J_p C J_pᵀ).
    """
    mask = model_mask(model)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    jg = error_jacobian(geometry, p, readings_from_poses(geometry, p))[:, :, mask]
    info_pose = np.linalg.inv(np.asarray(covariances, dtype=np.float64))
    info = np.einsum("nji,njk,nkl->il", jg, info_pose, jg)
    if prior_sigma is not None:
        info = info + np.diag(1.0 / np.asarray(prior_sigma, dtype=np.float64)[mask] ** 2)
    cov = np.linalg.inv(info)
    v = np.asarray(validation_poses, dtype=np.float64).reshape(-1, 6)
    jv = error_jacobian(geometry, v, readings_from_poses(geometry, v))[:, :, mask]
    pos = np.einsum("nij,jk,nik->n", jv[:, :3], cov, jv[:, :3])
    jo = _euler_rate_map(v) @ jv[:, 3:]
    ori = np.einsum("nij,jk,nik->n", jo, cov, jo)
    return CramerRao(float(np.sqrt(np.mean(pos))), float(np.degrees(np.sqrt(np.mean(ori)))), cov)
