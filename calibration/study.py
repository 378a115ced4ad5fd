"""The paper's §5.1 simulation study (Tables 1–3), on our geometry, with the Cramér–Rao floor per row.

Reading of the paper (its "variances" in mm² give σ = √variance):
- parameter sets I, II, III: all 48 parameters deviate by N(0, σ²), σ² = 0.01, 0.1, 1.0 mm²
  (scales by σ / stroke span, i.e. σ in mm-equivalents); the prior (geometry [tolerance]) is set to that σ;
- noise σ² = 0.0001, 0.001, 0.01, 0.1 mm² on every tooling-ball coordinate, then the Kabsch pose fit;
- pose sets 1–4: 64 factorial corners, 100 coordinate exchange, 100 random, 200 coordinate exchange,
  generated once at the nominal geometry;
- per trial: one true geometry per parameter set (the same truth for every row of that set, so the
  initial row is the "before" of every row), fresh validation poses drawn apart from the calibration
  set, and for each row fresh noise; identification with the 48-parameter model, prior on.
On a rig of another size every deviation and noise σ is scaled by `level_scale` (default: the rig's mean
stroke span / REFERENCE_STROKE_MM, 1 on the default rig), so a 36 mm precision stage sees micrometres.
Errors: estimation = rms over the 48 parameters of (estimate − truth) in mm-equivalents; position =
rms over validation poses and trials of ‖δp‖ (mm); orientation = rms of the rotation angle (degrees),
where δ = FK(identified geometry; true readings) − true pose. Reduction = 1 − after/before.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from calibration.errors import CalibrationError
from calibration.frames import pose_covariances
from calibration.identify import estimation_error, identify
from calibration.model import parameter_units
from calibration.observability import pose_set_figures
from calibration.paper import NOISE_VARIANCES, PAPER_INITIAL, PAPER_NAI, PARAMETER_SETS, paper_row
from calibration.poses import coordinate_exchange, factorial_poses, random_poses
from calibration.simulate import perturbed_geometry, simulate_samples
from calibration.validate import cramer_rao, pose_errors, rotation_angles
from kinematics import Geometry, Tolerance, parameter_sigmas, readings_from_poses, warm_up

FloatArray = NDArray[np.float64]
REFERENCE_STROKE_MM = 1180.0  # the default rig's stroke, the paper's size class: level scale 1
POSE_SETS: dict[int, tuple[str, int]] = {1: ("factorial", 64), 2: ("coordinate-exchange", 100),
                                         3: ("random", 100), 4: ("coordinate-exchange", 200)}


class StudyRow(NamedTuple):
    """One row: set, pose set, noise variance (mm²); our rms and reductions; Cramér–Rao floors; failures."""

    parameter_set: str
    pose_set: int
    noise_variance: float
    estimation_rms: float  # mm-equivalents
    position_rms: float  # mm
    orientation_rms: float  # deg
    estimation_reduction: float  # fraction
    position_reduction: float
    orientation_reduction: float
    floor_position: float  # Cramér–Rao, mm
    floor_orientation: float  # Cramér–Rao, deg
    extra_position_rms: dict[str, float]  # other models (e.g. "42"): position rms, mm
    failures: int

    def beats_paper(self) -> bool:
        """True when both the position and the orientation reduction are ≥ the paper's figure."""
        paper = paper_row(self.parameter_set, self.pose_set, self.noise_variance)
        return bool(100 * self.position_reduction >= paper[3]) and bool(100 * self.orientation_reduction >= paper[5])


@dataclass
class StudyResult:
    """All rows, the initial rms per set, the pose-set figures, settings, machine and timing."""

    rows: list[StudyRow]
    initial: dict[str, tuple[float, float, float]]  # set -> (estimation, position, orientation) rms
    pose_set_nai: dict[int, float]
    settings: dict[str, Any]
    elapsed_s: float
    machine: str = field(default_factory=lambda: machine_description())

    def failing_rows(self) -> list[StudyRow]:
        """Rows where our position or orientation reduction is below the paper's."""
        return [r for r in self.rows if not r.beats_paper()]

    def markdown(self) -> str:
        """Tables 1–3 in the paper's layout with the paper's figures beside ours and the Cramér–Rao floor."""
        out: list[str] = []
        extra = list(self.settings.get("models", ["48"]))[1:]
        for number, (name, variance) in enumerate(PARAMETER_SETS.items(), start=1):
            rows = [r for r in self.rows if r.parameter_set == name]
            if not rows:
                continue
            init, pinit = self.initial[name], PAPER_INITIAL[name]
            scale = float(self.settings.get("level_scale", 1.0))
            scaled = "" if scale == 1.0 else f", levels × {scale:.4g} on this rig"
            out.append(f"### Table {number}: parameter set {name} (σ² = {variance:g} mm², σ = {math.sqrt(variance):.4g} mm"
                       f"{scaled})")
            out.append("")
            head = ("| pose set | noise σ² (mm²) | est. rms | paper | reduct | paper | pos. rms (mm) | paper | reduct"
                    " | paper | CR floor pos. | ori. rms (°) | paper | reduct | paper | CR floor ori."
                    + "".join(f" | pos. rms {m}-model" for m in extra) + " | ≥ paper |")
            out.append(head)
            out.append("|" + "---|" * (head.count("|") - 1))
            out.append(f"| – | – | {init[0]:.4f} | {pinit[0]:.4f} | – | – | {init[1]:.4f} | {pinit[1]:.4f} | – | – | – "
                       f"| {init[2]:.4f} | {pinit[2]:.4f} | – | – | –" + " | –" * len(extra) + " | |")
            for r in rows:
                p = paper_row(name, r.pose_set, r.noise_variance)
                out.append(
                    f"| {r.pose_set} | {r.noise_variance:g} | {_mm(r.estimation_rms)} | {p[0]:.4f} | "
                    f"{_pct(r.estimation_reduction)} | {p[1]:g}% | {_mm(r.position_rms)} | {p[2]:.4f} | "
                    f"{_pct(r.position_reduction)} | {p[3]:g}% | {_mm(r.floor_position)} | {r.orientation_rms:.5f} | "
                    f"{p[4]:.4f} | {_pct(r.orientation_reduction)} | {p[5]:g}% | {r.floor_orientation:.5f}"
                    + "".join(f" | {_mm(r.extra_position_rms.get(m, math.nan))}" for m in extra)
                    + f" | {'yes' if r.beats_paper() else 'NO'}"
                    + (f" ({r.failures} failed)" if r.failures else "") + " |")
            out.append("")
        return "\n".join(out)

    def summary(self) -> str:
        """Settings, pose-set indices, timing and the rows that miss the paper's reductions."""
        failing = self.failing_rows()
        lines = [f"{self.settings['trials']} trials per row, seed {self.settings['seed']}, jobs {self.settings['jobs']}, "
                 f"{self.settings['validation_poses']} validation poses per trial, model {self.settings['models'][0]}, "
                 f"geometry '{self.settings['geometry']}'; {self.elapsed_s:.0f} s on {self.machine}",
                 "pose sets (noise amplification index O, ours / paper's): "
                 + ", ".join(f"{k}: {v:.3g} / {PAPER_NAI[k]:.3g}" for k, v in sorted(self.pose_set_nai.items())),
                 f"rows with reductions ≥ the paper's: {len(self.rows) - len(failing)} of {len(self.rows)}"]
        scale = float(self.settings.get("level_scale", 1.0))
        if scale != 1.0:
            lines.insert(1, f"levels scaled to the rig by {scale:.4g} (its stroke / {REFERENCE_STROKE_MM:g} mm): deviation "
                            f"and ball-noise σ are the paper's × {scale:.4g}, so the tables' mm figures are this rig's")
        for r in failing:
            lines.append(f"  below the paper: set {r.parameter_set}, pose set {r.pose_set}, noise {r.noise_variance:g}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready result."""
        return {"settings": self.settings, "elapsed_s": self.elapsed_s, "machine": self.machine,
                "initial": self.initial, "pose_set_nai": self.pose_set_nai,
                "rows": [{**r._asdict(), "paper": paper_row(r.parameter_set, r.pose_set, r.noise_variance),
                          "beats_paper": r.beats_paper()} for r in self.rows]}


def _mm(value: float) -> str:
    """mm with 4 decimals, or 3 significant digits below 0.001 mm (a precision rig)."""
    return f"{value:.4f}" if not abs(value) < 0.001 else f"{value:.3g}"


def _pct(fraction: float) -> str:
    value = 100 * fraction
    return f"{value:.2f}%" if value >= 99.0 else f"{value:.1f}%"


def machine_description() -> str:
    """CPU model, core count, Python and OS, for the study record."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {sys.version.split()[0]}, {platform.system()} {platform.release()}"


def rig_scale(nominal: Geometry) -> float:
    """The study's level scale for a rig: its mean stroke span / REFERENCE_STROKE_MM."""
    return float(np.mean(parameter_units(nominal)[7::8])) / REFERENCE_STROKE_MM


def study_geometry(nominal: Geometry, variance: float, level_scale: float = 1.0) -> Geometry:
    """The nominal geometry with its [tolerance] set to the parameter set's σ × level_scale (scales σ / span)."""
    sigma = math.sqrt(variance) * level_scale
    span = float(np.mean(parameter_units(nominal)[7::8]))
    return replace(nominal, tolerance=Tolerance(joint=sigma, offset=sigma, scale=sigma / span))


@dataclass(frozen=True, eq=False)
class _Context:
    nominal: Geometry
    pose_sets: dict[int, FloatArray]
    noise_variances: tuple[float, ...]
    models: tuple[str, ...]
    validation_poses: int
    seed: int
    level_scale: float


_CONTEXT: _Context | None = None


def _init_worker(context: _Context) -> None:
    global _CONTEXT
    _CONTEXT = context
    warm_up(context.nominal)


class _TrialOutcome(NamedTuple):
    parameter_set: str
    initial: tuple[float, float, float]  # mean squares: estimation, position, orientation
    rows: dict[tuple[int, float], tuple[float, float, float, dict[str, float], int]]


def _run_trial(parameter_set: str, trial: int) -> _TrialOutcome:
    """One true geometry of a parameter set, all (pose set, noise) rows; returns mean squares."""
    ctx = _CONTEXT
    assert ctx is not None, "study worker not initialised"
    set_index = list(PARAMETER_SETS).index(parameter_set)
    variance = PARAMETER_SETS[parameter_set]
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
    rows: dict[tuple[int, float], tuple[float, float, float, dict[str, float], int]] = {}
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
    return _TrialOutcome(parameter_set, initial, rows)


def build_pose_sets(nominal: Geometry, seed: int, pose_sets: Sequence[int] = tuple(POSE_SETS),
                    progress: bool = False) -> dict[int, FloatArray]:
    """The study's pose sets (mm, rad) at the nominal geometry, by number 1–4."""
    out: dict[int, FloatArray] = {}
    for number in pose_sets:
        method, count = POSE_SETS[number]
        rng = np.random.default_rng([seed, 1000 + number])
        if method == "factorial":
            out[number] = factorial_poses(nominal)
        elif method == "random":
            out[number] = random_poses(nominal, count, rng)
        else:
            bar = _bar(total=None, desc=f"pose set {number}: coordinate exchange, {count} poses", enabled=progress)

            def report(passes: int, value: float, bar: Any = bar) -> None:
                bar.set_postfix_str(f"pass {passes}, O={value:.3g}")

            result = coordinate_exchange(nominal, count, rng, progress=report)
            bar.close()
            out[number] = result.poses
    return out


def _bar(total: int | None, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, leave=True)


def run_study(nominal: Geometry, trials: int = 20, seed: int = 0, jobs: int = 1,
              parameter_sets: Sequence[str] = tuple(PARAMETER_SETS), noise_variances: Sequence[float] = NOISE_VARIANCES,
              pose_sets: Sequence[int] = tuple(POSE_SETS), models: Sequence[str] = ("48",),
              validation_poses: int = 50, progress: bool = False, level_scale: float | None = None) -> StudyResult:
    """Run the §5.1 study: Monte Carlo trials per (parameter set, pose set, noise) row; see module docstring."""
    if trials < 1:
        raise CalibrationError(f"trials must be at least 1, got {trials}")
    unknown = [s for s in parameter_sets if s not in PARAMETER_SETS]
    if unknown or any(n not in NOISE_VARIANCES for n in noise_variances) or any(p not in POSE_SETS for p in pose_sets):
        raise CalibrationError(f"unknown study rows; sets are {', '.join(PARAMETER_SETS)}, noise variances "
                               f"{', '.join(f'{v:g}' for v in NOISE_VARIANCES)}, pose sets 1-4")
    start = time.perf_counter()
    warm_up(nominal)
    poses = build_pose_sets(nominal, seed, pose_sets, progress)
    context = _Context(nominal, poses, tuple(noise_variances), tuple(models), validation_poses, seed,
                       rig_scale(nominal) if level_scale is None else level_scale)
    work = [(name, t) for name in parameter_sets for t in range(trials)]
    outcomes: list[_TrialOutcome] = []
    bar = _bar(total=len(work), desc=f"study: {len(work)} trials x {len(poses) * len(noise_variances)} rows",
               enabled=progress)
    if jobs <= 1:
        _init_worker(context)
        for name, t in work:
            outcomes.append(_run_trial(name, t))
            bar.update()
    else:
        # spawn, not fork: numpy's BLAS uses GNU OpenMP, which aborts a forked child
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(context,)) as pool:
            futures = [pool.submit(_run_trial, name, t) for name, t in work]
            for future in as_completed(futures):
                outcomes.append(future.result())
                bar.update()
    bar.close()
    return _aggregate(nominal, outcomes, poses, context, trials, seed, jobs, time.perf_counter() - start)


def _aggregate(nominal: Geometry, outcomes: list[_TrialOutcome], poses: dict[int, FloatArray], ctx: _Context,
               trials: int, seed: int, jobs: int, elapsed: float) -> StudyResult:
    initial: dict[str, tuple[float, float, float]] = {}
    rows: list[StudyRow] = []
    cr_validation = random_poses(nominal, 400, np.random.default_rng([seed, 2000]))
    for name, variance in PARAMETER_SETS.items():
        mine = [o for o in outcomes if o.parameter_set == name]
        if not mine:
            continue
        init = np.sqrt(np.mean([o.initial for o in mine], axis=0))
        initial[name] = (float(init[0]), float(init[1]), float(init[2]))
        prior_geometry = study_geometry(nominal, variance, ctx.level_scale)
        for pose_set in sorted(poses):
            for noise in ctx.noise_variances:
                values = [o.rows[(pose_set, noise)] for o in mine]
                est, pos, ori = (float(np.sqrt(np.mean([v[i] for v in values]))) for i in range(3))
                extra = {m: float(np.sqrt(np.mean([v[3][m] for v in values]))) for m in ctx.models[1:]}
                cov = pose_covariances(nominal.balls_platform, poses[pose_set], math.sqrt(noise) * ctx.level_scale)
                floor = cramer_rao(prior_geometry, poses[pose_set], cov, cr_validation, ctx.models[0],
                                   parameter_sigmas(prior_geometry))
                rows.append(StudyRow(name, pose_set, noise, est, pos, ori, 1 - est / init[0], 1 - pos / init[1],
                                     1 - ori / init[2], floor.position_mm, floor.orientation_deg, extra,
                                     int(sum(v[4] for v in values))))
    nai = {k: pose_set_figures(nominal, p).nai for k, p in poses.items()}
    settings = {"trials": trials, "seed": seed, "jobs": jobs, "validation_poses": ctx.validation_poses,
                "models": list(ctx.models), "geometry": nominal.name, "level_scale": ctx.level_scale,
                "noise_variances": list(ctx.noise_variances), "pose_sets": sorted(poses)}
    return StudyResult(rows, initial, nai, settings, elapsed)
