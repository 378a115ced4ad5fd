"""Tooling balls on a point-probing CMM: where to probe a ball, and the least-squares sphere through the points.

The I++ client reports ball centres (the interface the campaign uses), so the fit lives here with the driver.
A probed point is the probe tip's centre, so the points lie on a sphere of radius ball + tip radius.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vector = NDArray[np.float64]  # (3,) mm or unit


class SphereFit(NamedTuple):
    """Fitted centre (3,) mm, radius mm, rms of the radial residuals mm, centre 1-sigma (3,) mm, point count."""

    centre: Vector
    radius: float
    rms: float
    sigma: Vector
    points: int


class SphereFitError(ValueError):
    """Too few points, or points that do not fix a sphere (all in one plane)."""


def fit_sphere(points: ArrayLike, point_sigma_mm: float = 0.0) -> SphereFit:
    """Least-squares sphere (geometric distances, Gauss-Newton from the algebraic fit) through (N >= 4, 3) mm.

    The centre's sigma is s·sqrt(diag((JᵀJ)⁻¹)) with s the residual rms (N - 4 degrees of freedom), but never
    below the a priori point noise `point_sigma_mm`: five points leave one degree of freedom, too few to trust s.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 or not np.isfinite(p).all():
        raise SphereFitError(f"a sphere fit needs 4 or more finite points (N, 3), got shape {p.shape}")
    a = np.c_[2.0 * p, np.ones(len(p))]
    b = (p * p).sum(axis=1)
    if np.linalg.matrix_rank(a, tol=1e-9 * max(1.0, float(np.abs(a).max()))) < 4:
        raise SphereFitError("the probed points lie in one plane (or on a line), so they fix no sphere")
    solution, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = solution[:3]
    radius = math.sqrt(max(float(solution[3] + centre @ centre), 0.0))
    for _ in range(20):
        d = p - centre
        dist = np.linalg.norm(d, axis=1)
        residual = dist - radius
        jac = np.c_[-d / dist[:, None], -np.ones(len(p))]
        step, *_ = np.linalg.lstsq(jac, -residual, rcond=None)
        centre = centre + step[:3]
        radius += float(step[3])
        if float(np.abs(step).max()) < 1e-12:
            break
    d = p - centre
    dist = np.linalg.norm(d, axis=1)
    residual = dist - radius
    jac = np.c_[-d / dist[:, None], -np.ones(len(p))]
    rms = float(np.sqrt(np.mean(residual**2)))
    dof = len(p) - 4
    s = max(float(np.sqrt((residual**2).sum() / dof)) if dof else 0.0, point_sigma_mm)
    cov = np.linalg.pinv(jac.T @ jac)
    return SphereFit(centre, radius, rms, s * np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None)), len(p))


def probe_plan(centre: ArrayLike, radius_mm: float, count: int = 5, approach: ArrayLike = (0.0, 0.0, 1.0),
               polar_deg: float = 60.0) -> list[tuple[Vector, Vector]]:
    """(nominal surface point mm, outward normal) of `count` probings: the pole facing `approach`, then
    count - 1 around it at `polar_deg` from the pole, evenly spaced."""
    if count < 4:
        raise ValueError(f"a ball needs 4 or more probed points to fit a sphere, got {count}")
    c = np.asarray(centre, dtype=np.float64)
    pole = np.asarray(approach, dtype=np.float64)
    pole = pole / np.linalg.norm(pole)
    helper = np.array([1.0, 0.0, 0.0]) if abs(pole[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(pole, helper)
    u /= np.linalg.norm(u)
    v = np.cross(pole, u)
    polar = math.radians(polar_deg)
    normals = [pole]
    for k in range(count - 1):
        azimuth = 2.0 * math.pi * k / (count - 1)
        normals.append(math.cos(polar) * pole + math.sin(polar) * (math.cos(azimuth) * u + math.sin(azimuth) * v))
    return [(c + radius_mm * n, n) for n in normals]
