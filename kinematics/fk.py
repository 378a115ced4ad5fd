"""Forward kinematics (paper §2.2): Newton–Raphson on the leg lengths with the analytic 6×6 Jacobian.

The iteration stops on the residual (paper step 4) or the step (step 7) tolerance and has an iteration limit.
It never returns a pose it cannot vouch for: a reading outside stroke, a singular Jacobian, no convergence,
or a solution outside the plausibility envelope (the workspace widened by its own span on every side,
which rejects the other assembly modes) raises `FKError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import _kernels as k
from kinematics.errors import FKError
from kinematics.geometry import Geometry
from kinematics.pose import Pose, Poses

REASONS = {
    k.FK_NOT_CONVERGED: "no convergence within the iteration limit",
    k.FK_SINGULAR: "singular leg Jacobian",
    k.FK_OUT_OF_STROKE: "a reading lies outside the stroke",
    k.FK_IMPLAUSIBLE: "converged outside the plausibility envelope (another assembly mode)",
    k.FK_NOT_FINITE: "a reading or an intermediate value is not finite",
}
ADVICE = {
    k.FK_NOT_CONVERGED: "start from a closer guess (the last pose) or check the readings",
    k.FK_SINGULAR: "move away from the singular configuration; check the geometry",
    k.FK_OUT_OF_STROKE: "check the encoder and its zero; the leg is past its stroke limits",
    k.FK_IMPLAUSIBLE: "give a guess near the real pose; the readings may be inconsistent",
    k.FK_NOT_FINITE: "check the sensor values (NaN or infinity)",
}


@dataclass(frozen=True)
class FKSettings:
    """Tolerances: residual in mm (step 4), step in mm / rad (step 7), iteration limit, pivot ratio for singularity."""

    residual_tol: float = 1e-10
    step_tol: float = 1e-11
    max_iterations: int = 30
    singular_ratio: float = 1e-9


DEFAULT_SETTINGS = FKSettings()
# Below this many poses a batch runs on the calling thread: the parallel kernel's worker threads keep
# spinning after it returns and slow down the BLAS calls that typically follow (the LM's Jacobian).
PARALLEL_BATCH = 5000


class FKBatchResult(NamedTuple):
    """Poses (N, 6) mm and rad, status (N,) 0 = ok else an FK_* code, iterations (N,)."""

    poses: NDArray[np.float64]
    status: NDArray[np.int64]
    iterations: NDArray[np.int64]

    @property
    def ok(self) -> NDArray[np.bool_]:
        """True where the pose is trustworthy."""
        return self.status == k.FK_OK


@lru_cache(maxsize=64)
def plausibility_envelope(geometry: Geometry) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box that an FK solution must lie in: the workspace widened by its span, angles within ±80°."""
    span = geometry.workspace_max - geometry.workspace_min
    lo = geometry.workspace_min - span
    hi = geometry.workspace_max + span
    limit = np.radians(80.0)
    lo[3:] = np.maximum(lo[3:], -limit)
    hi[3:] = np.minimum(hi[3:], limit)
    return lo, hi


def forward_kinematics(geometry: Geometry, readings: ArrayLike, guess: ArrayLike | None = None,
                       settings: FKSettings = DEFAULT_SETTINGS) -> Pose:
    """Pose (6,) in mm and rad from six readings in mm, warm-started from `guess` (default: home)."""
    s = np.asarray(readings, dtype=np.float64)
    if s.shape != (6,):
        raise ValueError(f"forward_kinematics needs six readings, got shape {s.shape}")
    start = geometry.home if guess is None else np.asarray(guess, dtype=np.float64)
    lo, hi = plausibility_envelope(geometry)
    out = np.empty(6)
    status, iterations = k.fk_solve(geometry.base, geometry.platform, geometry.offset, geometry.scale,
                                    geometry.stroke, lo, hi, s, start, out, settings.residual_tol,
                                    settings.step_tol, settings.max_iterations, settings.singular_ratio)
    if status != k.FK_OK:
        raise fk_error(geometry, status, iterations, out if status != k.FK_OUT_OF_STROKE else start, s)
    return out


def forward_kinematics_batch(geometry: Geometry, readings: ArrayLike, guess: ArrayLike | None = None,
                             settings: FKSettings = DEFAULT_SETTINGS) -> FKBatchResult:
    """Poses for (N, 6) readings in mm; guess is None (home), one (6,) pose or (N, 6) poses. Check `.ok`."""
    s = np.ascontiguousarray(readings, dtype=np.float64).reshape(-1, 6)
    n = s.shape[0]
    start = geometry.home if guess is None else np.asarray(guess, dtype=np.float64)
    guesses: Poses = np.ascontiguousarray(np.broadcast_to(start, (n, 6)))
    lo, hi = plausibility_envelope(geometry)
    out = np.empty((n, 6))
    status = np.empty(n, dtype=np.int64)
    iterations = np.empty(n, dtype=np.int64)
    kernel = k.fk_batch if n >= PARALLEL_BATCH else k.fk_batch_serial
    kernel(geometry.base, geometry.platform, geometry.offset, geometry.scale, geometry.stroke, lo, hi,
               s, guesses, out, status, iterations, settings.residual_tol, settings.step_tol,
               settings.max_iterations, settings.singular_ratio)
    return FKBatchResult(out, status, iterations)


def raise_for_batch(geometry: Geometry, result: FKBatchResult, readings: ArrayLike) -> None:
    """Raise the FKError of the first failed pose of a batch, naming its index."""
    bad = np.flatnonzero(~result.ok)
    if bad.size:
        i = int(bad[0])
        error = fk_error(geometry, int(result.status[i]), int(result.iterations[i]), result.poses[i],
                         np.asarray(readings, dtype=np.float64).reshape(-1, 6)[i])
        raise FKError(error.reason, error.iterations, error.condition,
                      f"pose {i} of {len(result.status)} ({bad.size} failed); {error.detail}")


def fk_error(geometry: Geometry, status: int, iterations: int, pose: Pose, readings: NDArray[np.float64]) -> FKError:
    """The typed error for a failed FK, with the scaled Jacobian condition at the last iterate."""
    from kinematics.jacobian import scaled_condition

    condition = scaled_condition(geometry, pose) if np.all(np.isfinite(pose)) else float("inf")
    detail = ADVICE.get(status, "")
    if status == k.FK_OUT_OF_STROKE:
        outside = [f"leg {i + 1} reads {readings[i]:.3f} mm, stroke [{geometry.stroke[i, 0]:g}, {geometry.stroke[i, 1]:g}]"
                   for i in range(6) if not geometry.stroke[i, 0] <= readings[i] <= geometry.stroke[i, 1]]
        detail = "; ".join(outside) + "; " + detail
    return FKError(REASONS.get(status, f"status {status}"), iterations, condition, detail)
