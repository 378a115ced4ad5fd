"""Compiled kernels (numba, cached on disk) for IK, the leg Jacobian and Newton–Raphson FK.

Arrays in: base (6, 3), platform (6, 3), offset (6,), scale (6,), stroke (6, 2), poses in mm and rad.
FK status codes are the `FK_*` constants; the Python layer in fk.py turns them into typed errors.
"""

from __future__ import annotations

import numba as nb
import numpy as np

FK_OK = 0
FK_NOT_CONVERGED = 1
FK_SINGULAR = 2
FK_OUT_OF_STROKE = 3
FK_IMPLAUSIBLE = 4
FK_NOT_FINITE = 5

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def rotation_into(roll: float, pitch: float, yaw: float, out: np.ndarray) -> None:
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    out[0, 0] = cy * cp
    out[0, 1] = cy * sp * sr - sy * cr
    out[0, 2] = cy * sp * cr + sy * sr
    out[1, 0] = sy * cp
    out[1, 1] = sy * sp * sr + cy * cr
    out[1, 2] = sy * sp * cr - cy * sr
    out[2, 0] = -sp
    out[2, 1] = cp * sr
    out[2, 2] = cp * cr


@_jit
def lengths_and_jacobian(base: np.ndarray, platform: np.ndarray, pose: np.ndarray,
                         lengths: np.ndarray, jac: np.ndarray, rot: np.ndarray) -> None:
    """Leg lengths (6,) and d(length)/d(pose) (6, 6) at one pose; `rot` is (3, 3) scratch."""
    roll, pitch, yaw = pose[3], pose[4], pose[5]
    rotation_into(roll, pitch, yaw, rot)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # Columns of the Euler-rate map E: omega = E · [roll, pitch, yaw]_dot, base frame.
    e0x, e0y, e0z = cy * cp, sy * cp, -sp
    e1x, e1y = -sy, cy
    for i in range(6):
        ax, ay, az = platform[i, 0], platform[i, 1], platform[i, 2]
        rax = rot[0, 0] * ax + rot[0, 1] * ay + rot[0, 2] * az
        ray = rot[1, 0] * ax + rot[1, 1] * ay + rot[1, 2] * az
        raz = rot[2, 0] * ax + rot[2, 1] * ay + rot[2, 2] * az
        lx = rax + pose[0] - base[i, 0]
        ly = ray + pose[1] - base[i, 1]
        lz = raz + pose[2] - base[i, 2]
        length = np.sqrt(lx * lx + ly * ly + lz * lz)
        lengths[i] = length
        nx, ny, nz = lx / length, ly / length, lz / length
        # (R a) x n
        cx = ray * nz - raz * ny
        cy_ = raz * nx - rax * nz
        cz = rax * ny - ray * nx
        jac[i, 0] = nx
        jac[i, 1] = ny
        jac[i, 2] = nz
        jac[i, 3] = cx * e0x + cy_ * e0y + cz * e0z
        jac[i, 4] = cx * e1x + cy_ * e1y
        jac[i, 5] = cz


@_jit
def solve6(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> float:
    """Solve a·x = b (6×6) in place by partial-pivot elimination; returns min/max pivot ratio (0 if singular)."""
    n = 6
    pivot_min = np.inf
    pivot_max = 0.0
    for k in range(n):
        p = k
        best = abs(a[k, k])
        for r in range(k + 1, n):
            if abs(a[r, k]) > best:
                best = abs(a[r, k])
                p = r
        if best == 0.0:
            return 0.0
        if p != k:
            for c in range(n):
                a[k, c], a[p, c] = a[p, c], a[k, c]
            b[k], b[p] = b[p], b[k]
        pivot_min = min(pivot_min, best)
        pivot_max = max(pivot_max, best)
        inv = 1.0 / a[k, k]
        for r in range(k + 1, n):
            f = a[r, k] * inv
            if f != 0.0:
                for c in range(k + 1, n):
                    a[r, c] -= f * a[k, c]
                b[r] -= f * b[k]
    for k in range(n - 1, -1, -1):
        s = b[k]
        for c in range(k + 1, n):
            s -= a[k, c] * x[c]
        x[k] = s / a[k, k]
    return pivot_min / pivot_max


@_jit
def fk_solve(base: np.ndarray, platform: np.ndarray, offset: np.ndarray, scale: np.ndarray,
             stroke: np.ndarray, envelope_lo: np.ndarray, envelope_hi: np.ndarray,
             readings: np.ndarray, guess: np.ndarray, out: np.ndarray,
             residual_tol: float, step_tol: float, max_iter: int, singular_ratio: float) -> tuple[int, int]:
    """Newton–Raphson FK for one set of readings, from `guess`; writes the pose to `out`; returns (status, iterations)."""
    target = np.empty(6)
    for i in range(6):
        s = readings[i]
        if not np.isfinite(s):
            return FK_NOT_FINITE, 0
        if s < stroke[i, 0] or s > stroke[i, 1]:
            return FK_OUT_OF_STROKE, 0
        target[i] = offset[i] + (1.0 + scale[i]) * s
    lengths = np.empty(6)
    jac = np.empty((6, 6))
    rot = np.empty((3, 3))
    rhs = np.empty(6)
    step = np.empty(6)
    for k in range(6):
        out[k] = guess[k]
    for iteration in range(1, max_iter + 1):
        lengths_and_jacobian(base, platform, out, lengths, jac, rot)
        worst = 0.0
        for i in range(6):
            rhs[i] = target[i] - lengths[i]
            worst = max(worst, abs(rhs[i]))
        if not np.isfinite(worst):
            return FK_NOT_FINITE, iteration
        if worst <= residual_tol:
            return _plausible(out, envelope_lo, envelope_hi), iteration - 1
        if solve6(jac, rhs, step) < singular_ratio:
            return FK_SINGULAR, iteration
        size = 0.0
        for k in range(6):
            out[k] += step[k]
            size = max(size, abs(step[k]))
        if size <= step_tol:
            return _plausible(out, envelope_lo, envelope_hi), iteration
    return FK_NOT_CONVERGED, max_iter


@_jit
def _plausible(pose: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
    for k in range(6):
        if not (lo[k] <= pose[k] <= hi[k]):
            return FK_IMPLAUSIBLE
    return FK_OK


@nb.njit(parallel=True, cache=True, nogil=True)
def fk_batch(base: np.ndarray, platform: np.ndarray, offset: np.ndarray, scale: np.ndarray,
             stroke: np.ndarray, envelope_lo: np.ndarray, envelope_hi: np.ndarray,
             readings: np.ndarray, guesses: np.ndarray, out: np.ndarray, status: np.ndarray,
             iterations: np.ndarray, residual_tol: float, step_tol: float, max_iter: int,
             singular_ratio: float) -> None:
    """FK for N readings (N, 6) from N guesses (N, 6), in parallel; fills out, status and iterations."""
    for n in nb.prange(readings.shape[0]):
        s, it = fk_solve(base, platform, offset, scale, stroke, envelope_lo, envelope_hi, readings[n],
                         guesses[n], out[n], residual_tol, step_tol, max_iter, singular_ratio)
        status[n] = s
        iterations[n] = it


@_jit
def fk_batch_serial(base: np.ndarray, platform: np.ndarray, offset: np.ndarray, scale: np.ndarray,
             stroke: np.ndarray, envelope_lo: np.ndarray, envelope_hi: np.ndarray,
             readings: np.ndarray, guesses: np.ndarray, out: np.ndarray, status: np.ndarray,
             iterations: np.ndarray, residual_tol: float, step_tol: float, max_iter: int,
             singular_ratio: float) -> None:
    """FK for N readings (N, 6) from N guesses (N, 6), on this thread; fills out, status and iterations."""
    for n in range(readings.shape[0]):
        s, it = fk_solve(base, platform, offset, scale, stroke, envelope_lo, envelope_hi, readings[n],
                         guesses[n], out[n], residual_tol, step_tol, max_iter, singular_ratio)
        status[n] = s
        iterations[n] = it


@_jit
def leg_jacobians(base: np.ndarray, platform: np.ndarray, poses: np.ndarray,
                  lengths: np.ndarray, jacobians: np.ndarray) -> None:
    """Leg lengths (N, 6) and leg Jacobians (N, 6, 6) at N poses."""
    rot = np.empty((3, 3))
    for n in range(poses.shape[0]):
        lengths_and_jacobian(base, platform, poses[n], lengths[n], jacobians[n], rot)


@_jit
def ik_one(base: np.ndarray, platform: np.ndarray, offset: np.ndarray, scale: np.ndarray, stroke: np.ndarray,
           pose: np.ndarray, out: np.ndarray) -> bool:
    """Sensor readings (6,) of one pose into `out`; returns True when all lie within the stroke."""
    rot = np.empty((3, 3))
    rotation_into(pose[3], pose[4], pose[5], rot)
    inside = True
    for i in range(6):
        ax, ay, az = platform[i, 0], platform[i, 1], platform[i, 2]
        lx = rot[0, 0] * ax + rot[0, 1] * ay + rot[0, 2] * az + pose[0] - base[i, 0]
        ly = rot[1, 0] * ax + rot[1, 1] * ay + rot[1, 2] * az + pose[1] - base[i, 1]
        lz = rot[2, 0] * ax + rot[2, 1] * ay + rot[2, 2] * az + pose[2] - base[i, 2]
        reading = (np.sqrt(lx * lx + ly * ly + lz * lz) - offset[i]) / (1.0 + scale[i])
        out[i] = reading
        if not (stroke[i, 0] <= reading <= stroke[i, 1]):
            inside = False
    return inside
