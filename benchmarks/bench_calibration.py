"""Calibration figures: forward LM at 120 samples (48 and 42 parameters), against a finite-difference Jacobian
baseline; coordinate exchange time and its noise amplification index against random pose sets; the pose
error / Cramér–Rao floor with the CMM noise mis-stated 10× either way, on the default and the precision rig.

Groups: "calibration" (seconds), "pose_selection" (about a minute per coordinate-exchange run) and
"noise_scale" (a few minutes; prints its Markdown table on stderr).
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np
from scipy.optimize import least_squares

from benchmarks.common import median_seconds
from calibration.identify import forward_residual, identify, with_default_covariances
from calibration.model import ParameterModel
from calibration.observability import pose_set_figures
from calibration.poses import coordinate_exchange, random_poses
from calibration.samples import SampleSet
from calibration.simulate import perturbed_geometry, simulate_samples
from calibration.study.noise_trials import FACTORS, noise_table, run_noise_trials
from configs import shipped_path
from kinematics import default_geometry_path, load_geometry, warm_up

NOISE_RIGS = (("default", 0.01), ("precision-100", 0.001))  # rig, true CMM ball noise (mm)


def run_calibration() -> dict[str, float]:
    """Forward LM from nominal, 120 samples with 0.01 mm ball noise and 1 mm deviations: medians over 7 runs."""
    geometry = load_geometry(default_geometry_path())
    warm_up(geometry)
    rng = np.random.default_rng(0)
    truth = perturbed_geometry(geometry, 1.0, rng)
    samples = simulate_samples(truth, random_poses(geometry, 120, rng), 0.01, rng)
    identify(geometry, samples, start="nominal")  # warm caches
    lm48 = median_seconds(lambda: identify(geometry, samples, "48", start="nominal"), repeats=7)
    full48 = median_seconds(lambda: identify(geometry, samples, "48"), repeats=7)
    lm42 = median_seconds(lambda: identify(geometry, samples, "42", start="nominal"), repeats=7)
    plain48 = median_seconds(lambda: identify(geometry, samples, "48", prior=False, start="nominal"), repeats=7)
    bare = SampleSet(samples.readings, samples.poses)  # no covariance: the noise scale is estimated
    estimated48 = median_seconds(lambda: identify(geometry, bare, "48", start="nominal"), repeats=7)
    model = ParameterModel.build(geometry, "48", prior=True)
    whitened, _ = with_default_covariances(geometry, samples)

    def finite_difference() -> None:
        least_squares(forward_residual, model.x0(), jac="2-point", args=(model, whitened), method="lm",
                      x_scale=model.scales(), xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)

    numeric = median_seconds(finite_difference, repeats=3)
    return {
        "calib48_120_ms": lm48 * 1e3,
        "calib48_120_inverse_start_ms": full48 * 1e3,
        "calib48_120_no_prior_ms": plain48 * 1e3,
        "calib42_120_ms": lm42 * 1e3,
        "calib48_120_estimated_noise_ms": estimated48 * 1e3,
        "calib48_120_fd_jacobian_ms": numeric * 1e3,
        "calib48_analytic_jacobian_speedup": numeric / lm48,
    }


def run_pose_selection() -> dict[str, float]:
    """Coordinate exchange of 100 poses (median of 3 seeds) and its O against the median of 9 random 100-sets."""
    geometry = load_geometry(default_geometry_path())
    warm_up(geometry)
    times, nai = [], []
    for seed in range(3):
        start = time.perf_counter()
        result = coordinate_exchange(geometry, 100, np.random.default_rng(seed))
        times.append(time.perf_counter() - start)
        nai.append(pose_set_figures(geometry, result.poses).nai)
    random_nai = [pose_set_figures(geometry, random_poses(geometry, 100, np.random.default_rng(100 + s))).nai
                  for s in range(9)]
    return {
        "coordinate_exchange_100_s": statistics.median(times),
        "nai_coordinate_exchange_100": statistics.median(nai),
        "nai_random_100": statistics.median(random_nai),
        "nai_ratio_ce_vs_random_100": statistics.median(nai) / statistics.median(random_nai),
    }


def run_noise_scale() -> dict[str, float]:
    """Median of 10 seeded trials, position and orientation error / floor, ball noise stated 1×, 10×, 0.1×."""
    figures: dict[str, float] = {}
    rows = []
    for name, noise in NOISE_RIGS:
        geometry = load_geometry(shipped_path(f"{name}.toml"))
        warm_up(geometry)
        rows += run_noise_trials(geometry, noise, ("42", "48"), FACTORS, ("auto", "fixed"), trials=10)
    for r in rows:
        pos, ori = r.ratios()
        key = f"noise_{r.rig}_{r.model}_x{r.factor:g}_{'estimated' if r.mode == 'auto' else 'stated'}"
        figures[f"{key}_position_over_floor"] = pos
        figures[f"{key}_orientation_over_floor"] = ori
    figures["noise_estimated_worst_over_floor"] = max(max(r.ratios()) for r in rows if r.mode == "auto")
    print(noise_table(rows), file=sys.stderr)
    return figures


BENCHMARKS = {"calibration": run_calibration, "pose_selection": run_pose_selection, "noise_scale": run_noise_scale}
