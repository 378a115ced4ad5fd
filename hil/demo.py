"""`stewart demo`: the whole job on the embedded simulator, end to end.

1. start the simulator (its own process, slcan over pseudo-terminals) with a random true geometry;
2. run the calibration campaign over N poses (default: the shipped 120 coordinate-exchange poses) → run.mcap;
3. identify the 42- and 48-parameter models from the log → calibrated-42.toml, calibrated-48.toml;
4. drive fresh validation poses with the nominal and with each calibrated model, measure them with the CMM,
   and report the pose error before and after in the paper's Table 4/5 layout → report.json, pose-errors.png.

The sim's truth.toml is written for evaluation by people only; nothing here reads it.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import (
    ValidationReport,
    coordinate_exchange,
    error_row,
    identify,
    pose_difference,
    random_poses,
)
from hil.campaign import CampaignConfig, order_for_travel
from hil.log import format as fmt
from hil.loop import ControllerConfig, MotionLimits
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.run import DEFAULT_POSES, load_plan, run_session
from hil.session import Endpoints, SessionError, SimProcess
from hil.view import LiveView, plot_pose_errors, write_calibration_figures
from kinematics import Geometry, Poses, atomic_write_text, default_geometry_path, load_geometry, save_geometry

MODELS = ("nominal", "42", "48")
OUTPUT_FILES = ("run.mcap", "truth.toml", "calibrated-42.toml", "calibrated-48.toml", "report.json",
                "pose-errors.png", "figures-42", "figures-48", *(f"validate-{m}.mcap" for m in MODELS))
# The demo runs with a rig's defaults: host stalls of a shared machine are ridden through, no fault is reset.
DEMO_CAMPAIGN = CampaignConfig()
DEMO_CONTROLLER = ControllerConfig()


def calibration_poses(nominal: Geometry, count: int, seed: int) -> Poses:
    """The shipped 120-pose plan for the default rig, else coordinate exchange for `count` poses, travel-ordered."""
    if count == 120 and load_geometry(default_geometry_path()).same_as(nominal):
        return load_plan(DEFAULT_POSES)[0]
    poses = coordinate_exchange(nominal, count, np.random.default_rng(seed)).poses
    return poses[order_for_travel(poses, nominal.home, MotionLimits().velocity)]


def validation_poses(nominal: Geometry, count: int, seed: int) -> Poses:
    """Fresh random poses, drawn apart from the calibration set, travel-ordered."""
    poses = random_poses(nominal, count, np.random.default_rng(10_000 + seed))
    return poses[order_for_travel(poses, nominal.home, MotionLimits().velocity)]


@contextlib.contextmanager
def embedded_sim(seed: int, truth: Path, realtime: int) -> Iterator[tuple[Endpoints, str]]:
    """The simulator in its own process over slcan-pty; in-process on the virtual bus only where that fails."""
    try:
        with SimProcess(seed=seed, truth=truth, extra_args=("--realtime", str(realtime))) as endpoints:
            yield endpoints, "slcan-pty, separate process"
        return
    except (SessionError, OSError) as error:
        print(f"note: the simulator cannot run as its own process here ({error}); running it in-process on "
              "python-can's virtual bus instead", file=sys.stderr)
    from sim_backend import SimConfig, Simulator  # fallback only

    with Simulator(SimConfig(transport="virtual", channel=f"stewart-demo-{seed}", seed=seed,
                             truth_path=str(truth))) as sim:
        yield Endpoints.from_json(sim.endpoints()), "virtual bus, in-process"


def run_demo(out: Path, poses: int = 120, seed: int = 0, validation: int = 12, progress: bool = True,
             realtime: int = DEFAULT_PRIORITY, live: LiveView | None = None) -> dict[str, Any]:
    """The end-to-end demo into folder `out`; returns the report (also written to out/report.json)."""
    start = time.monotonic()
    scheduling = enable_realtime(realtime)
    out.mkdir(parents=True, exist_ok=True)
    nominal = load_geometry(default_geometry_path())
    plan = calibration_poses(nominal, poses, seed)
    checks = validation_poses(nominal, validation, seed)
    timings: dict[str, float] = {}
    report: dict[str, Any] = {"seed": seed, "calibration_poses": len(plan), "validation_poses": len(checks)}
    with embedded_sim(seed, out / "truth.toml", realtime) as (endpoints, transport):
        report["transport"] = transport
        report["scheduling"] = scheduling
        t = time.monotonic()
        calibration = run_session(endpoints, nominal, plan, list(range(len(plan))), out / "run.mcap",
                                  campaign=DEMO_CAMPAIGN, controller_config=DEMO_CONTROLLER, progress=progress,
                                  geometry_source="configs/default.toml", live=live)
        timings["campaign_s"] = time.monotonic() - t
        if calibration.result.interrupted:
            raise RuntimeError(f"the calibration campaign was interrupted: {calibration.result.interrupted}")
        t = time.monotonic()
        samples = fmt.read_samples(out / "run.mcap")
        models: dict[str, Geometry] = {"nominal": nominal}
        identification: dict[str, Any] = {}
        for model in ("42", "48"):
            result = identify(nominal, samples, model)
            models[model] = result.geometry
            save_geometry(result.geometry, out / f"calibrated-{model}.toml",
                          comment=f"{model}-parameter model identified by 'stewart demo' from run.mcap "
                                  f"({len(samples)} samples, seed {seed})")
            write_calibration_figures(out / f"figures-{model}", result, samples)
            identification[model] = {"parameters": len(result.names), "reduced_chi2": result.reduced_chi2,
                                     "max_sigma_mm": float(np.max(result.sigma[~np.char.endswith(
                                         np.array(result.names), ".scale")])),
                                     "evaluations": result.evaluations}
        timings["identification_s"] = time.monotonic() - t
        errors: dict[str, NDArray[np.float64]] = {}
        for name in MODELS:
            t = time.monotonic()
            run = run_session(endpoints, models[name], checks, list(range(len(checks))), out / f"validate-{name}.mcap",
                              campaign=DEMO_CAMPAIGN, controller_config=DEMO_CONTROLLER, progress=progress,
                              geometry_source=f"calibrated-{name}.toml" if name != "nominal" else "configs/default.toml",
                              live=live)
            timings[f"validate_{name}_s"] = time.monotonic() - t
            if run.result.interrupted:
                raise RuntimeError(f"the validation run of the {name} model was interrupted: {run.result.interrupted}")
            taken = run.result.measured
            errors[name] = np.array([pose_difference(taken[i], checks[i]) if i in taken else np.full(6, np.nan)
                                     for i in range(len(checks))])
    rows = {name: error_row(name, errors[name]) for name in MODELS}
    tables = {model: ValidationReport((rows["nominal"], rows[model]), folds=0,
                                      title=f"CMM-measured pose error at {len(checks)} validation poses, "
                                            f"{model}-parameter model (mm, degrees)").table() for model in ("48", "42")}
    plot_pose_errors(out / "pose-errors.png", errors, "validation pose",
                     "CMM-measured pose error at the validation poses")
    timings["total_s"] = time.monotonic() - start
    report.update({
        "samples": len(samples), "skipped": calibration.result.skipped, "identification": identification,
        "rows": {name: {"rms_position_mm": row.position.tolist(), "rms_orientation_deg": row.orientation.tolist(),
                        "sum_position_mm": row.position_sum, "sum_orientation_deg": row.orientation_sum,
                        "poses": row.samples} for name, row in rows.items()},
        "position_rms_ratio_48": rows["48"].position_sum / rows["nominal"].position_sum,
        "position_rms_ratio_42": rows["42"].position_sum / rows["nominal"].position_sum,
        "tables": tables, "timings_s": timings, "loop": calibration.loop,
    })
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    return report
