"""Observability of a pose set: noise amplification index (paper eqs. 19–20), condition number, log det.

Scaling (so that the figures compare pose sets, not units): the stacked error Jacobian J_G (6N × n) is
evaluated at the nominal geometry, each pose's six rows are whitened by the Kabsch pose information
of the geometry's platform tooling balls at 1 mm ball noise (U·J with UᵀU = C⁻¹, so position and
orientation rows both count per mm of CMM noise), and each column is expressed per mm-equivalent
(joints and offsets per mm, scales per stroke span: see `calibration.model`). With singular values
σ_1 ≥ … ≥ σ_p of that matrix, O = σ_p²/σ_1, condition = σ_1/σ_p and log det = Σ 2·ln σ_i (D-optimality).
Larger O and log det and smaller condition are better.

The same SVD (`observability_of`) also judges an identification: there the rows are whitened by the samples'
own pose covariances, and `check_identifiable` refuses a rank-deficient subset before any fit, naming the
combinations that no pose sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import IdentifiabilityError
from calibration.frames import pose_informations
from calibration.model import ModelSpec, ParameterModel, model_mask, parameter_units
from calibration.residuals import whitened_jacobian
from calibration.samples import SampleSet
from kinematics import PARAMETER_NAMES, Geometry, error_jacobian, readings_from_poses

Contributions = NDArray[np.float64]  # (N, 6, n) whitened, column-scaled J_G blocks
INDEX_KINDS = ("nai", "dopt", "condition")
ACCURACY_KINDS = ("g", "i")  # minimise the worst (G-optimal) / mean (I-optimal) predicted position variance
DESIGN_KINDS = INDEX_KINDS + ACCURACY_KINDS
RANK_TOLERANCE = 1e-9  # singular value below this fraction of the largest (scaled) one = not identifiable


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
class Observability:
    """Singular values of a whitened, column-scaled Jacobian; rank, condition, weakest combinations."""

    singular_values: NDArray[np.float64]
    rank: int
    condition: float
    least_observable: tuple[Combination, ...]


def observability_of(jacobian: ArrayLike, names: tuple[str, ...], units: ArrayLike,
                     count: int = 3) -> Observability:
    """Rank, condition and the `count` least observable combinations of a whitened (m, n) Jacobian."""
    scaled = np.asarray(jacobian, dtype=np.float64) / np.asarray(units, dtype=np.float64)  # per mm-equivalent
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


def check_identifiable(model: ParameterModel, samples: SampleSet) -> Observability:
    """Raise IdentifiabilityError for too few samples or a rank-deficient data Jacobian; else its figures."""
    n, count = model.size, len(samples)
    if 6 * count < n:
        raise IdentifiabilityError(
            f"{count} samples give {6 * count} equations for {n} parameters; need at least {math.ceil(n / 6)} "
            "samples (in practice 5-10x more, well spread). Fix: measure more poses or choose a smaller --model")
    obs = observability_of(whitened_jacobian(model.nominal, model, samples), model.names, model.units(), count=n)
    if obs.rank < n:
        raise IdentifiabilityError(rank_deficiency_message(obs, n, samples))
    return Observability(obs.singular_values, obs.rank, obs.condition, obs.least_observable[:3])


def rank_deficiency_message(obs: Observability, n: int, samples: SampleSet, shown: int = 3) -> str:
    """The cause first (how many distinct poses), then at most `shown` unseen combinations and a count of the rest."""
    missing = n - obs.rank
    distinct = len(np.unique(np.round(samples.poses, 6), axis=0))
    cause = (f"the {len(samples)} samples hold only {distinct} distinct pose(s), and at least "
             f"{math.ceil(n / 6)} are needed" if 6 * distinct < n else "no pose moves some of them")
    combos = "; ".join(c.describe(4) for c in obs.least_observable[:min(shown, missing)])
    rest = f" (and {missing - shown} more)" if missing > shown else ""
    return (f"the samples cannot identify {missing} combination(s) of the {n} chosen parameters (rank {obs.rank}): "
            f"{cause}. Unseen: {combos}{rest}. Fix: add poses that move the legs over more of their stroke and "
            "workspace, or drop those parameters from --model")


class PoseSetFigures(NamedTuple):
    """Noise amplification index O, condition number, log det (D-optimality), pose count, singular values."""

    nai: float
    condition: float
    log_det: float
    size: int
    singular_values: NDArray[np.float64]

    def describe(self) -> str:
        """One line for the CLI."""
        return (f"{self.size} poses: noise amplification index O = {self.nai:.4g}, condition {self.condition:.4g}, "
                f"log det {self.log_det:.4g}")


def whitening_for_balls(geometry: Geometry, poses: ArrayLike, ball_sigma_mm: float = 1.0) -> NDArray[np.float64]:
    """U (N, 6, 6) with UᵀU = pose information of the platform balls at noise σ (mm)."""
    info = pose_informations(geometry.balls_platform, poses, ball_sigma_mm)
    return np.ascontiguousarray(np.swapaxes(np.linalg.cholesky(info), 1, 2))


def contributions(geometry: Geometry, poses: ArrayLike, mask: NDArray[np.bool_]) -> Contributions:
    """Whitened, column-scaled J_G blocks (N, 6, n) of poses (mm, rad) at the geometry (see module doc)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    readings = readings_from_poses(geometry, p)
    jg = error_jacobian(geometry, p, readings)[:, :, mask] / parameter_units(geometry)[mask]
    out: Contributions = np.einsum("nij,njk->nik", whitening_for_balls(geometry, p), jg)
    return out


def information(blocks: Contributions) -> NDArray[np.float64]:
    """Information matrix (n, n) Σ AᵀA of the blocks."""
    out: NDArray[np.float64] = np.einsum("nij,nik->jk", blocks, blocks)
    return out


def index_from_eigenvalues(eigenvalues: ArrayLike, kind: str = "nai") -> NDArray[np.float64]:
    """Index of information matrices from their ascending eigenvalues (..., n): nai, dopt or condition (as 1/cond)."""
    lam = np.maximum(np.asarray(eigenvalues, dtype=np.float64), 0.0)
    lo, hi = lam[..., 0], lam[..., -1]
    if kind == "nai":
        out: NDArray[np.float64] = lo / np.sqrt(np.maximum(hi, 1e-300))
    elif kind == "dopt":
        out = np.sum(np.log(np.maximum(lam, 1e-300)), axis=-1)
    elif kind == "condition":
        out = np.sqrt(lo / np.maximum(hi, 1e-300))
    else:
        raise ValueError(f"unknown index {kind!r}; use one of {', '.join(INDEX_KINDS)}")
    return out


def prediction_rows(geometry: Geometry, poses: ArrayLike, mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Position rows (M, 3, n) of J_G at poses (mm, rad), columns per mm-equivalent: the pose error per parameter."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    jg = error_jacobian(geometry, p, readings_from_poses(geometry, p))[:, :3, mask]
    out: NDArray[np.float64] = jg / parameter_units(geometry)[mask]
    return out


def predicted_variances(infos: ArrayLike, rows: ArrayLike) -> NDArray[np.float64]:
    """tr(J_m C J_mᵀ) (..., M) in mm² per mm² of ball noise, C = info⁻¹, for information matrices (..., n, n)."""
    info = np.asarray(infos, dtype=np.float64)
    r = np.asarray(rows, dtype=np.float64)
    flat = r.reshape(-1, r.shape[-1])  # (3M, n)
    ridge = 1e-12 * np.trace(info, axis1=-2, axis2=-1)[..., None, None] / info.shape[-1]
    solved = np.linalg.solve(info + ridge * np.eye(info.shape[-1]), np.broadcast_to(flat.T, (*info.shape[:-2],
                                                                                               *flat.T.shape)))
    per_row = np.einsum("rj,...jr->...r", flat, solved)
    out: NDArray[np.float64] = per_row.reshape(*per_row.shape[:-1], r.shape[0], 3).sum(axis=-1)
    return out


def design_score(infos: ArrayLike, kind: str, rows: ArrayLike | None = None) -> NDArray[np.float64]:
    """What coordinate exchange maximises (...,): an index of INDEX_KINDS, or −(worst | mean) predicted variance
    at the prediction `rows` (see `prediction_rows`) for "g" | "i"."""
    if kind in INDEX_KINDS:
        return index_from_eigenvalues(np.linalg.eigvalsh(np.asarray(infos, dtype=np.float64)), kind)
    if kind not in ACCURACY_KINDS or rows is None:
        raise ValueError(f"unknown criterion {kind!r} (or no prediction rows); use one of {', '.join(DESIGN_KINDS)}")
    variances = predicted_variances(infos, rows)
    out: NDArray[np.float64] = -(variances.max(axis=-1) if kind == "g" else variances.mean(axis=-1))
    return out


def pose_set_figures(geometry: Geometry, poses: ArrayLike, model: ModelSpec = "48") -> PoseSetFigures:
    """O = σ_p²/σ_1, condition σ_1/σ_p and log det of the scaled stacked J_G of poses (mm, rad)."""
    mask = model_mask(model)
    blocks = contributions(geometry, poses, mask)  # already per mm-equivalent
    names = tuple(n for n, m in zip(PARAMETER_NAMES, mask, strict=True) if m)
    obs = observability_of(blocks.reshape(-1, blocks.shape[2]), names, np.ones(blocks.shape[2]), count=0)
    s = obs.singular_values
    smin, smax = float(s[-1]), float(s[0])
    return PoseSetFigures(
        nai=smin**2 / smax if smax > 0 else 0.0,
        condition=obs.condition,
        log_det=float(2.0 * np.sum(np.log(np.maximum(s, 1e-300)))),
        size=blocks.shape[0],
        singular_values=s,
    )
