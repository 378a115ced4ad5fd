"""The study's pure trial function and what it needs: the context, the pose sets and the prior per set.

`run_trial(context, (parameter set, trial))` draws one true geometry of the set and runs every (pose set,
noise) row on it. Its seeds come from (seed, set, trial, row) alone, so a trial gives the same numbers in
any process, on any backend, in any order. Outcomes are mean squares; `outcome_to_json` /
`outcome_from_json` carry them through a resume file without changing a bit.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from calibration import (
    coordinate_exchange,
    estimation_error,
    factorial_poses,
    identify,
    parameter_units,
    perturbed_geometry,
    pose_errors,
    random_poses,
    rotation_angles,
    simulate_samples,
)
from calibration.errors import CalibrationError
from calibration.study.paper import PARAMETER_SETS
from kinematics import Geometry, Tolerance, readings_from_poses, warm_up

FloatArray = NDArray[np.float64]
REFERENCE_STROKE_MM = 1180.0  # the default rig's stroke, the paper's size class: level scale 1
POSE_SETS: dict[int, tuple[str, int]] = {1: ("factorial", 64), 2: ("coordinate-exchange", 100),
                                         3: ("random", 100), 4: ("coordinate-exchange", 200)}
RowValue = tuple[float, float, float, dict[str, float], int]  # est, pos, ori mean squares; extra models; failures


def rig_scale(nominal: Geometry) -> float:
    """The study's level scale for a rig: its mean stroke span / REFERENCE_STROKE_MM."""
    return float(np.mean(parameter_units(nominal)[7::8])) / REFERENCE_STROKE_MM


def study_geometry(nominal: Geometry, variance: float, level_scale: float = 1.0) -> Geometry:
    """The nominal geometry with its [tolerance] set to the parameter set's σ × level_scale (scales σ / span)."""
    sigma = math.sqrt(variance) * level_scale
    span = float(np.mean(parameter_units(nominal)[7::8]))
    return replace(nominal, tolerance=Tolerance(joint=sigma, offset=sigma, scale=sigma / span))


def set_seed_index(name: str) -> int:
    """The seed index of a parameter set: its place among the paper's I-III, else a stable hash of its name."""
    return list(PARAMETER_SETS).index(name) if name in PARAMETER_SETS else 1000 + zlib.crc32(name.encode()) % 10**6


@dataclass(frozen=True, eq=False)
class StudyContext:
    """Everything a trial reads; sent to each worker once."""

    nominal: Geometry
    pose_sets: dict[int, FloatArray]
    noise_variances: tuple[float, ...]
    models: tuple[str, ...]
    validation_poses: int
    seed: int
    level_scale: float
    parameter_sets: dict[str, float]  # name -> deviation variance, mm²


class TrialOutcome(NamedTuple):
    """Mean squares of one trial: the initial (estimation, position, orientation) and every row's."""

    parameter_set: str
    initial: tuple[float, float, float]
    rows: dict[tuple[int, float], RowValue]


def setup_worker(context: StudyContext) -> None:
    """Compile the kernels once per worker process."""
    warm_up(context.nominal)


def run_trial(ctx: StudyContext, key: tuple[str, int]) -> TrialOutcome:
    """One true geometry of a parameter set, all (pose set, noise) rows; returns mean squares."""
    parameter_set, trial = key
    set_index = set_seed_index(parameter_set)
    variance = ctx.parameter_sets[parameter_set]
    prior_geometry = study_geometry(ctx.nominal, variance, ctx.level_scale)
    truth = perturbed_geometry(ctx.nominal, math.sqrt(variance) * ctx.level_scale,
                               np.random.default_rng([ctx.seed, set_index, trial, 0]))
    validation = random_poses(ctx.nominal, ctx.validation_poses, np.random.default_rng([ctx.seed, set_index, trial, 1]))
    true_readings = readings_from_poses(truth, validation)

    def squares(geometry: Geometry) -> tuple[float, float, float]:
        errors = pose_errors(geometry, true_readings, validation)
        ok = np.all(np.isfinite(errors), axis=1)
        est = float(np.mean(estimation_error(truth, geometry) ** 2))
        return (est, float(np.mean(np.sum(errors[ok, :3] ** 2, axis=1))),
                float(np.mean(np.degrees(rotation_angles(errors[ok], validation[ok])) ** 2)))

    initial = squares(ctx.nominal)
    rows: dict[tuple[int, float], RowValue] = {}
    for pose_set, poses in ctx.pose_sets.items():
        for noise_index, noise in enumerate(ctx.noise_variances):
            rng = np.random.default_rng([ctx.seed, set_index, trial, 2, pose_set, noise_index])
            samples = simulate_samples(truth, poses, math.sqrt(noise) * ctx.level_scale, rng)
            failures = 0
            extra: dict[str, float] = {}
            result_squares = initial
            for k, model in enumerate(ctx.models):
                try:
                    geometry = identify(prior_geometry, samples, model).geometry
                    value = squares(geometry)
                except CalibrationError:
                    failures += 1
                    value = initial
                if k == 0:
                    result_squares = value
                else:
                    extra[model] = value[1]
            rows[(pose_set, noise)] = (*result_squares, extra, failures)
    return TrialOutcome(parameter_set, initial, rows)


def outcome_to_json(outcome: TrialOutcome) -> dict[str, Any]:
    """A JSON-ready outcome (floats round-trip exactly)."""
    return {"set": outcome.parameter_set, "initial": list(outcome.initial),
            "rows": [[p, n, *v[:3], v[3], v[4]] for (p, n), v in outcome.rows.items()]}


def outcome_from_json(data: Mapping[str, Any]) -> TrialOutcome:
    """The outcome `outcome_to_json` wrote."""
    rows = {(int(r[0]), float(r[1])): (float(r[2]), float(r[3]), float(r[4]), dict(r[5]), int(r[6]))
            for r in data["rows"]}
    initial = tuple(float(v) for v in data["initial"])
    return TrialOutcome(str(data["set"]), (initial[0], initial[1], initial[2]), rows)


def progress_bar(total: int | None, desc: str, enabled: bool) -> Any:
    """A tqdm bar on stderr (disabled: a no-op bar)."""
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, leave=True)


def build_pose_sets(nominal: Geometry, seed: int, pose_sets: Sequence[int] = tuple(POSE_SETS),
                    progress: bool = False, definitions: Mapping[int, tuple[str, int]] | None = None,
                    ) -> dict[int, FloatArray]:
    """The study's pose sets (mm, rad) at the nominal geometry, by number (definitions default to POSE_SETS)."""
    known = POSE_SETS if definitions is None else definitions
    out: dict[int, FloatArray] = {}
    for number in pose_sets:
        method, count = known[number]
        rng = np.random.default_rng([seed, 1000 + number])
        if method == "factorial":
            out[number] = factorial_poses(nominal)
        elif method == "random":
            out[number] = random_poses(nominal, count, rng)
        else:
            bar = progress_bar(total=None, desc=f"pose set {number}: coordinate exchange, {count} poses", enabled=progress)

            def report(passes: int, value: float, bar: Any = bar) -> None:
                bar.set_postfix_str(f"pass {passes}, O={value:.3g}")

            result = coordinate_exchange(nominal, count, rng, progress=report)
            bar.close()
            out[number] = result.poses
    return out
