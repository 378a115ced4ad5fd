"""`stewart accuracy`: the predicted pose error of a calibrated geometry over the workspace, as a CSV map."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from calibration import CalibrationError, random_poses, read_poses_csv
from calibration.accuracy import accuracy_summary, predict_accuracy, workspace_grid, write_accuracy_csv
from hil.cli.options import add_force
from hil.cli.outputs import OutputPlan
from kinematics import load_geometry


def add_subparser(subparsers: Any) -> None:
    """Register `accuracy`."""
    acc = subparsers.add_parser(
        "accuracy", help="predicted pose error of a calibrated geometry over the workspace (CSV map, figure)",
        description="Propagate the parameter covariance that 'stewart calibrate' wrote into the geometry through "
                    "the pose-error Jacobian: the predicted 1σ error (µm, arcsec) and 95 % bound of the pose FK "
                    "gives from the true leg readings, at each pose. Poses outside the workspace or the stroke are "
                    "reported as outside, not extrapolated.")
    acc.add_argument("geometry", help="calibrated geometry TOML with a [covariance] table")
    where = acc.add_mutually_exclusive_group(required=True)
    where.add_argument("--poses", metavar="P.csv", help="poses CSV (x,y,z,roll,pitch,yaw in mm and degrees)")
    where.add_argument("--grid", type=int, metavar="N", help="N levels per axis over the workspace box (N⁶ poses)")
    where.add_argument("--random", type=int, metavar="N", help="N random poses in the workspace box and the stroke")
    acc.add_argument("--seed", type=int, default=0, help="seed of --random (default 0)")
    acc.add_argument("-o", "--output", required=True, metavar="MAP.csv", help="accuracy map CSV to write")
    acc.add_argument("--figure", metavar="MAP.png", help="also write slices through home with the worst poses marked")
    add_force(acc)
    acc.set_defaults(run=run_accuracy)


def run_accuracy(args: argparse.Namespace) -> int:
    """Predict the accuracy at the poses, print the summary, write the map (and figure)."""
    OutputPlan().read(args.geometry, args.poses).write(args.output, "accuracy map") \
        .write(args.figure, "accuracy figure").check(args.force)
    geometry = load_geometry(args.geometry)
    if geometry.covariance is None:
        raise CalibrationError(f"{args.geometry}: the geometry carries no [covariance] table, so its accuracy is "
                               "unknown. Fix: run stewart calibrate SAMPLES -o CAL.toml and give that file")
    if args.poses is not None:
        poses, _ = read_poses_csv(args.poses)
    elif args.grid is not None:
        poses = workspace_grid(geometry, args.grid)
    else:
        if args.random < 1:
            raise CalibrationError(f"--random {args.random}: need at least one pose. Fix: give --random 200")
        poses = random_poses(geometry, args.random, np.random.default_rng(args.seed), margin_mm=0.0)
    accuracy = predict_accuracy(geometry, poses)
    print(f"{args.geometry}: covariance of {len(geometry.covariance.names)} parameters, model "
          f"{geometry.covariance.model}")
    print(accuracy_summary(accuracy))
    write_accuracy_csv(args.output, accuracy)
    written = [args.output]
    if args.figure:
        from hil.view import plot_accuracy_map

        plot_accuracy_map(args.figure, geometry, accuracy)
        written.append(args.figure)
    print(f"wrote {', '.join(written)}")
    return 0
