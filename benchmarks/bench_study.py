"""Study and pose-design figures beyond one process: trial throughput per backend, Dask's overhead per task,
and multi-start coordinate exchange (noise amplification index against random poses, pose error / floor).

Groups: "study_backends" (about a minute) and "pose_multistart" (16 exchanges of 100 poses: minutes).
Both start a LocalCluster of 2 single-thread worker processes, as `--dask local --jobs 2` does.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Any

import numpy as np

from calibration.executors import (
    Executor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
    overhead_per_task,
    run_map,
)
from calibration.frames import pose_covariances
from calibration.observability import pose_set_figures
from calibration.poses import multistart_exchange, random_poses
from calibration.study.trials import StudyContext, build_pose_sets, run_trial, setup_worker, study_geometry
from calibration.validate import cramer_rao
from kinematics import Geometry, default_geometry_path, load_geometry, parameter_sigmas, warm_up

PAPER_NAI_RATIO = 6.71e-5 / 3.26e-6  # the paper's coordinate exchange over random at 100 poses: 20.6x
TRIALS = 8
ROUNDS = 2


def _context(geometry: Geometry, pose_sets: dict[int, Any], noise: tuple[float, ...]) -> StudyContext:
    return StudyContext(geometry, pose_sets, noise, ("48",), 20, 0, 1.0, {"II": 0.1})


def run_study_backends() -> dict[str, float]:
    """Trials/s of one small study (set II, pose sets 1 and 3, two noise levels) per backend; same numbers.

    The backends take turns, ROUNDS times, and each keeps its fastest round: on a shared machine the least
    disturbed one. The overhead per task is the marginal cost of an empty task (250 minus 50 of them).
    """
    geometry = load_geometry(default_geometry_path())
    warm_up(geometry)
    context = _context(geometry, build_pose_sets(geometry, 0, (1, 3)), (0.001, 0.01))
    keys = [("II", t) for t in range(TRIALS)]
    figures: dict[str, float] = {}
    start = time.perf_counter()
    dask = make_executor(2, "local")
    figures["dask_local_cluster_start_s"] = time.perf_counter() - start
    backends: list[tuple[str, Executor]] = [("jobs1", SerialExecutor()), ("jobs2", ProcessExecutor(2)),
                                            ("dask_local2", dask)]
    outcomes, best = {}, {name: math.inf for name, _ in backends}
    try:
        for _ in range(ROUNDS):
            for name, executor in backends:
                start = time.perf_counter()
                outcomes[name] = run_map(executor, setup_worker, run_trial, context, keys)
                best[name] = min(best[name], time.perf_counter() - start)
        for name, executor in backends[1:]:
            few, many = overhead_per_task(executor, 50) * 50, overhead_per_task(executor, 250) * 250
            figures[f"{name}_overhead_per_task_ms"] = (many - few) / 200 * 1e3
            figures[f"{name}_map_startup_s"] = few - (many - few) / 4
    finally:
        dask.close()
    assert outcomes["jobs1"] == outcomes["jobs2"] == outcomes["dask_local2"], "backends disagree"
    for name, seconds in best.items():
        figures[f"study_{name}_trials_per_s"] = TRIALS / seconds
        figures[f"study_{name}_s"] = seconds
    figures["dask_overhead_per_trial_ms"] = figures["dask_local2_overhead_per_task_ms"]
    figures["dask_vs_jobs2_extra_per_trial_ms"] = (best["dask_local2"] - best["jobs2"]) / TRIALS * 1e3
    return figures


def run_pose_multistart() -> dict[str, float]:
    """Best of 1, 4 and 16 exchanges (100 poses, one run of 16 starts): O over random, and error / floor."""
    geometry = load_geometry(default_geometry_path())
    warm_up(geometry)
    executor = make_executor(2, "local")
    start = time.perf_counter()
    try:
        result = multistart_exchange(geometry, 100, 0, 16, executor=executor, done=lambda *_: None)
        exchange_s = time.perf_counter() - start
        random_sets = [random_poses(geometry, 100, np.random.default_rng(100 + s)) for s in range(9)]
        random_nai = [pose_set_figures(geometry, p).nai for p in random_sets]
        median_random = statistics.median(random_nai)
        figures: dict[str, float] = {"multistart_16_exchanges_s": exchange_s, "nai_random_100": median_random,
                                     "nai_ratio_paper": PAPER_NAI_RATIO}
        chosen = {0: random_sets[int(np.argsort(random_nai)[4])]}  # the median random set
        for starts in (1, 4, 16):
            # the best of the first `starts` starts: best-of-S as a run with --starts S would keep it
            values = result.values[:starts]
            nai = max(values)
            figures[f"nai_ratio_ce_vs_random_100_starts{starts}"] = nai / median_random
            chosen[starts] = result.results[int(np.argmax(values))].poses
        figures.update(_error_over_floor(geometry, chosen, executor))
    finally:
        executor.close()
    return figures


def _error_over_floor(geometry: Geometry, chosen: dict[int, Any], executor: Executor) -> dict[str, float]:
    """Position rms after calibration (set II, ball noise σ² 0.01 mm², 8 trials) and its Cramér–Rao floor."""
    noise = 0.01
    context = _context(geometry, chosen, (noise,))
    outcomes = run_map(executor, setup_worker, run_trial, context, [("II", t) for t in range(8)])
    prior = study_geometry(geometry, 0.1)
    validation = random_poses(geometry, 400, np.random.default_rng([0, 2000]))
    figures: dict[str, float] = {}
    for label, poses in chosen.items():
        name = "random" if label == 0 else f"starts{label}"
        rms = math.sqrt(statistics.fmean(o.rows[(label, noise)][1] for o in outcomes))
        floor = cramer_rao(prior, poses, pose_covariances(geometry.balls_platform, poses, math.sqrt(noise)),
                           validation, "48", parameter_sigmas(prior)).position_mm
        figures[f"position_rms_{name}_mm"] = rms
        figures[f"cr_floor_position_{name}_mm"] = floor
        figures[f"position_over_floor_{name}"] = rms / floor
    return figures


BENCHMARKS = {"study_backends": run_study_backends, "pose_multistart": run_pose_multistart}
