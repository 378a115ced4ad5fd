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
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from calibration import cramer_rao, pose_covariances, pose_set_figures, random_poses
from calibration.errors import CalibrationError
from calibration.executors import Done, Executor, make_executor, run_map
from calibration.study.paper import NOISE_VARIANCES, PAPER_INITIAL, PAPER_NAI, PARAMETER_SETS, paper_row
from calibration.study.trials import (
    POSE_SETS,
    REFERENCE_STROKE_MM,
    FloatArray,
    StudyContext,
    TrialOutcome,
    build_pose_sets,
    progress_bar,
    rig_scale,
    run_trial,
    setup_worker,
    study_geometry,
)
from kinematics import Geometry, parameter_sigmas, warm_up

__all__ = ["NOISE_VARIANCES", "PARAMETER_SETS", "POSE_SETS", "REFERENCE_STROKE_MM", "StudyResult", "StudyRow",
           "build_pose_sets", "rig_scale", "run_study", "study_geometry"]
TrialKey = tuple[str, int]  # (parameter set, trial)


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
    comparable: bool = True  # the paper has this row (its set, pose set and noise level)

    def paper(self) -> tuple[float, ...] | None:
        """The paper's (est, %, pos, %, ori, %) for this row, or None when it has no such row."""
        return paper_row(self.parameter_set, self.pose_set, self.noise_variance) if self.comparable else None

    def beats_paper(self) -> bool:
        """True when both the position and the orientation reduction are ≥ the paper's (or it has no such row)."""
        paper = self.paper()
        return paper is None or (bool(100 * self.position_reduction >= paper[3])
                                 and bool(100 * self.orientation_reduction >= paper[5]))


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
        variances = dict(self.settings.get("parameter_sets") or PARAMETER_SETS)
        custom = [n for n in variances if n not in PARAMETER_SETS]
        for name, variance in variances.items():
            number = (list(PARAMETER_SETS).index(name) if name in PARAMETER_SETS
                      else len(PARAMETER_SETS) + custom.index(name)) + 1
            rows = [r for r in self.rows if r.parameter_set == name]
            if not rows:
                continue
            init = self.initial[name]
            pinit = PAPER_INITIAL[name] if PARAMETER_SETS.get(name) == variance else None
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
            pi = ("–", "–", "–") if pinit is None else tuple(f"{v:.4f}" for v in pinit)
            out.append(f"| – | – | {init[0]:.4f} | {pi[0]} | – | – | {init[1]:.4f} | {pi[1]} | – | – | – "
                       f"| {init[2]:.4f} | {pi[2]} | – | – | –" + " | –" * len(extra) + " | |")
            for r in rows:
                paper = r.paper()
                p = ("–",) * 6 if paper is None else (f"{paper[0]:.4f}", f"{paper[1]:g}%", f"{paper[2]:.4f}",
                                                      f"{paper[3]:g}%", f"{paper[4]:.4f}", f"{paper[5]:g}%")
                verdict = "–" if paper is None else "yes" if r.beats_paper() else "NO"
                out.append(
                    f"| {r.pose_set} | {r.noise_variance:g} | {_mm(r.estimation_rms)} | {p[0]} | "
                    f"{_pct(r.estimation_reduction)} | {p[1]} | {_mm(r.position_rms)} | {p[2]} | "
                    f"{_pct(r.position_reduction)} | {p[3]} | {_mm(r.floor_position)} | {r.orientation_rms:.5f} | "
                    f"{p[4]} | {_pct(r.orientation_reduction)} | {p[5]} | {r.floor_orientation:.5f}"
                    + "".join(f" | {_mm(r.extra_position_rms.get(m, math.nan))}" for m in extra)
                    + f" | {verdict}" + (f" ({r.failures} failed)" if r.failures else "") + " |")
            out.append("")
        return "\n".join(out)

    def summary(self) -> str:
        """Settings, pose-set indices, timing and the rows that miss the paper's reductions."""
        failing = self.failing_rows()
        compared = sum(r.comparable for r in self.rows)
        lines = [f"{self.settings['trials']} trials per row, seed {self.settings['seed']}, {self.settings['backend']}, "
                 f"{self.settings['validation_poses']} validation poses per trial, model {self.settings['models'][0]}, "
                 f"geometry '{self.settings['geometry']}'; {self.elapsed_s:.0f} s on {self.machine}",
                 "pose sets (noise amplification index O, ours / paper's): "
                 + ", ".join(f"{k}: {v:.3g} / {PAPER_NAI[k]:.3g}" if self._paper_pose_set(k) else f"{k}: {v:.3g} / –"
                             for k, v in sorted(self.pose_set_nai.items())),
                 f"rows with reductions ≥ the paper's: {compared - len(failing)} of {compared}"]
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
                "rows": [{**r._asdict(), "paper": r.paper(), "beats_paper": r.beats_paper()} for r in self.rows]}

    def _paper_pose_set(self, number: int) -> bool:
        definitions = self.settings.get("pose_set_definitions", {})
        return number in PAPER_NAI and tuple(definitions.get(number, POSE_SETS[number])) == POSE_SETS.get(number)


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


def run_study(nominal: Geometry, trials: int = 20, seed: int = 0, jobs: int = 1,
              parameter_sets: Sequence[str] = tuple(PARAMETER_SETS), noise_variances: Sequence[float] = NOISE_VARIANCES,
              pose_sets: Sequence[int] = tuple(POSE_SETS), models: Sequence[str] = ("48",),
              validation_poses: int = 50, progress: bool = False, level_scale: float | None = None, *,
              executor: Executor | None = None, variances: Mapping[str, float] | None = None,
              pose_definitions: Mapping[int, tuple[str, int]] | None = None,
              finished: Mapping[TrialKey, TrialOutcome] | None = None, done: Done | None = None) -> StudyResult:
    """Run the §5.1 study: Monte Carlo trials per (parameter set, pose set, noise) row; see module docstring.

    `executor` (default: from `jobs`) runs the trials; `variances` and `pose_definitions` add sets beyond the
    paper's; `finished` trials are reused and not rerun; `done(key, outcome)` follows each new trial.
    """
    variances = dict(PARAMETER_SETS) if variances is None else dict(variances)
    definitions = dict(POSE_SETS) if pose_definitions is None else dict(pose_definitions)
    if trials < 1:
        raise CalibrationError(f"trials must be at least 1, got {trials}")
    if (any(s not in variances for s in parameter_sets) or any(p not in definitions for p in pose_sets)
            or any(not (n >= 0 and math.isfinite(n)) for n in noise_variances)):
        raise CalibrationError(f"unknown study rows; sets are {', '.join(variances)}, pose sets "
                               f"{', '.join(map(str, definitions))}, noise variances ≥ 0 mm²")
    start = time.perf_counter()
    warm_up(nominal)
    poses = build_pose_sets(nominal, seed, pose_sets, progress, definitions)
    context = StudyContext(nominal, poses, tuple(noise_variances), tuple(models), validation_poses, seed,
                           rig_scale(nominal) if level_scale is None else level_scale,
                           {name: variances[name] for name in parameter_sets})
    work = [(name, t) for name in parameter_sets for t in range(trials)]
    known = dict(finished or {})
    todo = [key for key in work if key not in known]
    bar = progress_bar(total=len(work), desc=f"study: {len(work)} trials x {len(poses) * len(noise_variances)} rows",
                       enabled=progress)
    bar.update(len(work) - len(todo))

    def finish(key: Any, outcome: Any) -> None:
        if done is not None:
            done(key, outcome)
        bar.update()

    owned = executor is None
    runner = make_executor(jobs) if executor is None else executor
    try:
        fresh = run_map(runner, setup_worker, run_trial, context, todo, finish) if todo else []
    finally:
        bar.close()
        if owned:
            runner.close()
    known.update(zip(todo, fresh, strict=True))
    outcomes = [known[key] for key in work]  # key order, never completion order: identical sums on any backend
    result = _aggregate(nominal, outcomes, poses, context, trials, definitions, time.perf_counter() - start)
    result.settings["backend"] = runner.description
    return result


def _aggregate(nominal: Geometry, outcomes: list[TrialOutcome], poses: dict[int, FloatArray], ctx: StudyContext,
               trials: int, definitions: Mapping[int, tuple[str, int]], elapsed: float) -> StudyResult:
    initial: dict[str, tuple[float, float, float]] = {}
    rows: list[StudyRow] = []
    cr_validation = random_poses(nominal, 400, np.random.default_rng([ctx.seed, 2000]))
    for name, variance in ctx.parameter_sets.items():
        mine = [o for o in outcomes if o.parameter_set == name]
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
                comparable = (PARAMETER_SETS.get(name) == variance and definitions[pose_set] == POSE_SETS.get(pose_set)
                              and noise in NOISE_VARIANCES)
                rows.append(StudyRow(name, pose_set, noise, est, pos, ori, float(1 - est / init[0]),
                                     float(1 - pos / init[1]), float(1 - ori / init[2]), floor.position_mm, floor.orientation_deg, extra,
                                     int(sum(v[4] for v in values)), comparable))
    nai = {k: pose_set_figures(nominal, p).nai for k, p in poses.items()}
    settings = {"trials": trials, "seed": ctx.seed, "validation_poses": ctx.validation_poses,
                "models": list(ctx.models), "geometry": nominal.name, "level_scale": ctx.level_scale,
                "noise_variances": list(ctx.noise_variances), "pose_sets": sorted(poses),
                "parameter_sets": dict(ctx.parameter_sets),
                "pose_set_definitions": {k: list(definitions[k]) for k in sorted(poses)}}
    return StudyResult(rows, initial, nai, settings, elapsed)
