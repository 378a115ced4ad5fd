"""Calibration pose sets inside the workspace box and the stroke limits (mm, rad).

- `factorial_poses`: the 2^6 = 64 corners of the workspace box (a corner outside the stroke is pulled
  toward home until it fits);
- `random_poses`: uniform in the box, rejecting poses outside the stroke;
- `coordinate_exchange`: starts from random poses and, pose by pose and coordinate by coordinate, moves
  each coordinate to the level (of `levels` across the box) that most improves the chosen index of the
  whole set (see `calibration.observability`), until a full pass changes nothing.
Every pose keeps `margin_mm` between each reading and its stroke ends, so a geometry that deviates from
nominal by its tolerance still reaches it. The default margin follows the rig: MARGIN_FRACTION of the
shortest stroke span (10 mm on the default rig's 1180 mm, 0.3 mm on a 36 mm precision stage).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from calibration.executors import Done, Executor, SerialExecutor, run_map
from calibration.model import ModelSpec, model_mask
from calibration.observability import (
    ACCURACY_KINDS,
    DESIGN_KINDS,
    contributions,
    design_score,
    information,
    predicted_variances,
    prediction_rows,
)
from kinematics import Geometry, readings_from_poses, warm_up

Poses = NDArray[np.float64]  # (N, 6) mm, rad
MARGIN_FRACTION = 10.0 / 1180.0  # of the stroke span
METHODS = ("factorial", "random", "coordinate-exchange")
SAMPLE_RANDOM, SAMPLE_SEED = 136, 2026  # the workspace sample of g/i: the 64 corners and 136 random poses


def stroke_margin(geometry: Geometry, margin_mm: float | None = None) -> float:
    """The stroke margin (mm): `margin_mm` when given, else MARGIN_FRACTION of the shortest stroke span."""
    if margin_mm is not None:
        return float(margin_mm)
    return MARGIN_FRACTION * float(np.min(geometry.stroke[:, 1] - geometry.stroke[:, 0]))


def within_stroke(geometry: Geometry, poses: ArrayLike, margin_mm: float | None = None) -> NDArray[np.bool_]:
    """True (N,) where every reading is at least the margin (mm; default the rig's own) inside its stroke."""
    margin_mm = stroke_margin(geometry, margin_mm)
    readings = readings_from_poses(geometry, poses)
    ok: NDArray[np.bool_] = np.all((readings >= geometry.stroke[:, 0] + margin_mm)
                                   & (readings <= geometry.stroke[:, 1] - margin_mm), axis=1)
    return ok


def factorial_poses(geometry: Geometry, margin_mm: float | None = None) -> Poses:
    """The 64 corners of the workspace box (mm, rad); corners outside the stroke are pulled toward home."""
    lo, hi = geometry.workspace_min, geometry.workspace_max
    corners = np.array([[hi[j] if bit else lo[j] for j, bit in enumerate(bits)]
                        for bits in itertools.product((0, 1), repeat=6)])
    ok = within_stroke(geometry, corners, margin_mm)
    for i in np.flatnonzero(~ok):
        low, high = 0.0, 1.0  # fraction of the way from home to the corner
        for _ in range(40):
            mid = 0.5 * (low + high)
            if within_stroke(geometry, geometry.home + mid * (corners[i] - geometry.home), margin_mm)[0]:
                low = mid
            else:
                high = mid
        corners[i] = geometry.home + low * (corners[i] - geometry.home)
    if not within_stroke(geometry, corners, margin_mm).all():
        raise CalibrationError("home itself is not inside the stroke margin. Fix: check workspace.home")
    return corners


def random_poses(geometry: Geometry, count: int, rng: np.random.Generator,
                 margin_mm: float | None = None) -> Poses:
    """`count` poses uniform in the workspace box (mm, rad), all inside the stroke margin."""
    if count < 1:
        raise CalibrationError(f"pose count must be at least 1, got {count}")
    lo, hi = geometry.workspace_min, geometry.workspace_max
    found: list[Poses] = []
    total, tries = 0, 0
    while total < count:
        batch = lo + (hi - lo) * rng.random((max(2 * (count - total), 16), 6))
        batch = batch[within_stroke(geometry, batch, margin_mm)]
        found.append(batch)
        total += len(batch)
        tries += 1
        if tries > 1000:
            raise CalibrationError("almost no pose of the workspace box lies inside the stroke. "
                                   "Fix: check the geometry's workspace and stroke")
    return np.concatenate(found)[:count]


class ExchangeResult(NamedTuple):
    """Poses (N, 6) mm/rad, the index after each pass, and the number of passes."""

    poses: Poses
    history: list[float]
    passes: int


def coordinate_exchange(geometry: Geometry, count: int, rng: np.random.Generator, index: str = "nai",
                        model: ModelSpec = "48", levels: int = 9, max_passes: int = 30,
                        margin_mm: float | None = None, start: ArrayLike | None = None,
                        progress: Callable[[int, float], None] | None = None) -> ExchangeResult:
    """Optimise `count` poses (mm, rad) by coordinate exchange: maximise the index ("nai", "dopt", "condition"),
    or minimise the worst ("g") or mean ("i") predicted position variance over `workspace_sample`.

    "g" without a `start` starts from the D-optimal exchange of the same generator: the worst case alone is a
    flat criterion that stalls from random poses (120 default-rig poses: 2.69 µm worst from random, 2.52 µm
    from the D-optimal set, whose own worst is 2.54 µm).
    """
    if index not in DESIGN_KINDS:
        raise CalibrationError(f"unknown index {index!r}. Fix: use one of {', '.join(DESIGN_KINDS)}")
    mask = model_mask(model)
    if index == "g" and start is None:
        start = coordinate_exchange(geometry, count, rng, "dopt", model, levels, max_passes, margin_mm).poses
    rows = prediction_rows(geometry, workspace_sample(geometry), mask) if index in ACCURACY_KINDS else None
    poses = random_poses(geometry, count, rng, margin_mm) if start is None else np.array(start, dtype=np.float64)
    if len(poses) * 6 < mask.sum():
        raise CalibrationError(f"{len(poses)} poses cannot identify {int(mask.sum())} parameters; "
                               f"give at least {-(-int(mask.sum()) // 6)}")
    blocks = contributions(geometry, poses, mask)
    info = information(blocks)
    current = float(design_score(info, index, rows))
    grid = np.linspace(geometry.workspace_min, geometry.workspace_max, levels)  # (levels, 6)
    history = [current]
    passes = 0
    for passes in range(1, max_passes + 1):
        changed = 0
        for k in rng.permutation(len(poses)):
            for j in rng.permutation(6):
                candidates = np.repeat(poses[k][None], levels, axis=0)
                candidates[:, j] = grid[:, j]
                ok = within_stroke(geometry, candidates, margin_mm)
                if not ok.any():
                    continue
                candidates = candidates[ok]
                new = contributions(geometry, candidates, mask)
                trial = (info - blocks[k].T @ blocks[k])[None] + np.einsum("cij,cik->cjk", new, new)
                values = design_score(trial, index, rows)
                best = int(np.argmax(values))
                if values[best] > current + 1e-9 * (current if rows is None else abs(current)) + 1e-300 * (current == 0):
                    poses[k] = candidates[best]
                    blocks[k] = new[best]
                    info = trial[best]
                    current = float(values[best])
                    changed += 1
        info = information(blocks)  # refresh against drift of the rank-6 updates
        current = float(design_score(info, index, rows))
        history.append(current)
        if progress is not None:
            progress(passes, current)
        if changed == 0:
            break
    return ExchangeResult(poses, history, passes)


class MultiStart(NamedTuple):
    """The best of several independent exchanges: its result, its start, and every start's final index."""

    best: ExchangeResult
    best_start: int
    values: list[float]
    results: list[ExchangeResult]  # every start's, in start order


@dataclass(frozen=True)
class _ExchangeJob:
    geometry: Geometry
    count: int
    seed: int
    index: str
    model: ModelSpec
    margin_mm: float | None
    max_passes: int


def start_rng(seed: int, start: int) -> np.random.Generator:
    """The generator of one start: start 0 is `default_rng(seed)` (the single exchange), others their own."""
    return np.random.default_rng(seed if start == 0 else [seed, start])


def _setup_exchange(job: _ExchangeJob) -> None:
    warm_up(job.geometry)


def _exchange_start(job: _ExchangeJob, start: int) -> ExchangeResult:
    return coordinate_exchange(job.geometry, job.count, start_rng(job.seed, start), job.index, job.model,
                               margin_mm=job.margin_mm, max_passes=job.max_passes)


def multistart_exchange(geometry: Geometry, count: int, seed: int, starts: int, index: str = "nai",
                        model: ModelSpec = "48", margin_mm: float | None = None, executor: Executor | None = None,
                        done: Done | None = None, max_passes: int = 30) -> MultiStart:
    """`starts` independent coordinate exchanges (on `executor`, default this process); the best by `index`."""
    if starts < 1:
        raise CalibrationError(f"--starts must be at least 1, got {starts}")
    if index not in DESIGN_KINDS:
        raise CalibrationError(f"unknown index {index!r}. Fix: use one of {', '.join(DESIGN_KINDS)}")
    job = _ExchangeJob(geometry, count, seed, index, model, margin_mm, max_passes)
    results = run_map(executor or SerialExecutor(), _setup_exchange, _exchange_start, job, list(range(starts)), done)
    values = [r.history[-1] for r in results]
    best = int(np.argmax(values))  # ties: the lowest start
    return MultiStart(results[best], best, values, results)


def workspace_sample(geometry: Geometry) -> Poses:
    """Where g/i judge a design (mm, rad): the 64 box corners (pulled into the stroke) and 136 fixed random poses."""
    rng = np.random.default_rng(SAMPLE_SEED)
    return np.concatenate([factorial_poses(geometry, 0.0), random_poses(geometry, SAMPLE_RANDOM, rng, 0.0)])


def design_accuracy(geometry: Geometry, poses: ArrayLike, ball_sigma_mm: float, model: ModelSpec = "48",
                    sample: ArrayLike | None = None) -> tuple[float, float]:
    """Worst and RMS predicted position σ (µm) over the workspace sample after calibrating on `poses` with CMM
    ball noise σ (mm), no prior: the figures "g" and "i" optimise."""
    mask = model_mask(model)
    info = information(contributions(geometry, poses, mask))
    rows = prediction_rows(geometry, workspace_sample(geometry) if sample is None else sample, mask)
    variances = predicted_variances(info, rows) * ball_sigma_mm**2
    return float(np.sqrt(variances.max()) * 1000.0), float(np.sqrt(variances.mean()) * 1000.0)


def generate_poses(method: str, geometry: Geometry, count: int | None, rng: np.random.Generator,
                   index: str = "nai", model: ModelSpec = "48", margin_mm: float | None = None) -> Poses:
    """Poses by method name: "factorial" (64, count must be None or 64), "random", "coordinate-exchange"."""
    if method == "factorial":
        if count not in (None, 64):
            raise CalibrationError(f"factorial always gives the 64 corners of the workspace box, not {count}. "
                                   "Fix: leave out -n or use --method random/coordinate-exchange")
        return factorial_poses(geometry, margin_mm)
    if count is None:
        count = 100
    if method == "random":
        return random_poses(geometry, count, rng, margin_mm)
    if method == "coordinate-exchange":
        return coordinate_exchange(geometry, count, rng, index, model, margin_mm=margin_mm).poses
    raise CalibrationError(f"unknown method {method!r}. Fix: use one of {', '.join(METHODS)}")
