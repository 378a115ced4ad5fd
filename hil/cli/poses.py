"""`stewart poses`: calibration poses (factorial, random, coordinate exchange) and their observability."""

from __future__ import annotations

import argparse
import math
import statistics
from typing import Any

import numpy as np

from calibration import (
    DEFAULT_BALL_SIGMA_MM,
    INDEX_KINDS,
    METHODS,
    cramer_rao,
    design_accuracy,
    generate_poses,
    multistart_exchange,
    pose_covariances,
    pose_set_figures,
    random_poses,
    write_poses_csv,
)
from calibration.executors import make_executor
from hil.cli.options import add_force, add_geometry, add_progress
from hil.cli.outputs import OutputPlan
from hil.cli.study import add_backend
from kinematics import Geometry, load_geometry, parameter_sigmas

RANDOM_SETS = 9  # random sets the chosen one is compared with (their median index)
CRITERIA = {"g": "g", "i": "i", "nai": "nai", "d": "dopt"}  # --criterion -> the exchange's criterion


def add_subparser(subparsers: Any) -> None:
    """Register `poses`."""
    poses = subparsers.add_parser(
        "poses", help="generate calibration poses (factorial, random, coordinate exchange)",
        description="Write calibration poses (x,y,z,roll,pitch,yaw in mm and degrees), all inside the stroke, and "
                    "print the noise amplification index, condition and log det of their error Jacobian.")
    poses.add_argument("--method", required=True, choices=METHODS)
    poses.add_argument("-n", type=int, default=None, help="pose count (default 100; factorial is always 64)")
    poses.add_argument("--seed", type=int, default=0)
    add_geometry(poses, "nominal geometry TOML")
    choose = poses.add_mutually_exclusive_group()
    choose.add_argument("--criterion", choices=tuple(CRITERIA),
                        help="what coordinate exchange optimises: g minimises the worst predicted position σ over a "
                             "workspace sample (the 64 corners and 136 random poses; G-optimal), i its mean "
                             "(I-optimal), nai maximises the noise amplification index, d log det (D-optimal); "
                             "default nai")
    choose.add_argument("--index", choices=INDEX_KINDS,
                        help="the older name of --criterion for the indices: nai, dopt or condition")
    poses.add_argument("--starts", type=int, default=1,
                       help="coordinate exchange: independent starts, the best by --index is kept (default 1)")
    add_backend(poses)
    poses.add_argument("--ball-noise", type=float, default=None, metavar="MM",
                       help="also print the Cramér–Rao floor of the post-calibration pose error for CMM ball "
                            "noise σ (mm), with the geometry's [tolerance] as the prior")
    poses.add_argument("--margin", type=float, default=None,
                       help="stroke margin in mm every reading keeps (default: 1/118 of the shortest stroke span, "
                            "10 mm on the shipped rig)")
    poses.add_argument("--model", default="48", help="parameters the figures refer to (default 48)")
    poses.add_argument("-o", "--output", required=True, help="poses CSV to write")
    add_force(poses)
    add_progress(poses)
    poses.set_defaults(run=run_poses)


def run_poses(args: argparse.Namespace) -> int:
    """Generate the poses, print their figures, write the CSV."""
    OutputPlan().read(args.geometry).write(args.output, "poses CSV").check(args.force)
    geometry = load_geometry(args.geometry)
    args.index = CRITERIA[args.criterion] if args.criterion else args.index or "nai"
    if args.method == "coordinate-exchange":
        poses = _exchange(args, geometry)
    else:
        if args.starts != 1:
            print(f"--starts {args.starts} ignored: {args.method} poses have no start to choose")
        poses = generate_poses(args.method, geometry, args.n, np.random.default_rng(args.seed), args.index,
                               args.model, args.margin)
    figures = pose_set_figures(geometry, poses, args.model)
    print(f"{args.method}: {figures.describe()}")
    randoms = [pose_set_figures(geometry, random_poses(geometry, len(poses), np.random.default_rng([args.seed, 9000 + k]),
                                                      args.margin), args.model).nai for k in range(RANDOM_SETS)]
    print(f"O is {figures.nai / statistics.median(randoms):.3g}x the median of {RANDOM_SETS} random sets of "
          f"{len(poses)} poses")
    noise = DEFAULT_BALL_SIGMA_MM if args.ball_noise is None else args.ball_noise
    worst, rms = design_accuracy(geometry, poses, noise, args.model)
    print(f"predicted position σ after calibration over the workspace sample (ball noise {noise * 1000:g} µm, no "
          f"prior): worst {worst:.4g} µm, rms {rms:.4g} µm")
    if args.ball_noise is not None:
        validation = random_poses(geometry, 400, np.random.default_rng([args.seed, 2000]))
        floor = cramer_rao(geometry, poses, pose_covariances(geometry.balls_platform, poses, args.ball_noise),
                           validation, args.model, parameter_sigmas(geometry))
        print(f"Cramér–Rao floor after calibration at ball noise {args.ball_noise:g} mm: position "
              f"{floor.position_mm:.4g} mm, orientation {floor.orientation_deg:.4g}° (rms over 400 random poses)")
    write_poses_csv(args.output, poses)
    print(f"wrote {args.output}")
    return 0


def _exchange(args: argparse.Namespace, geometry: Geometry) -> Any:
    from calibration.study import progress_bar

    count = 100 if args.n is None else args.n
    executor = make_executor(args.jobs, args.dask)
    bar = progress_bar(total=args.starts, desc=f"coordinate exchange, {count} poses, {args.starts} starts",
                       enabled=not args.no_progress and args.starts > 1)
    try:
        result = multistart_exchange(geometry, count, args.seed, args.starts, args.index, args.model, args.margin,
                                     executor, done=lambda key, _: bar.update())
    finally:
        bar.close()
        executor.close()
    if args.starts > 1:
        shown = result.values if args.index in INDEX_KINDS else [math.sqrt(-v) for v in result.values]
        what = args.index if args.index in INDEX_KINDS else f"{args.index} (predicted σ per mm of ball noise)"
        print(f"{args.starts} starts on {executor.description}: {what} "
              + ", ".join(f"{v:.4g}" for v in shown) + f"; kept start {result.best_start}")
    return result.best.poses
