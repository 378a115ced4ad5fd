"""`stewart poses`: calibration poses (factorial, random, coordinate exchange) and their observability."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from calibration.observability import INDEX_KINDS, pose_set_figures
from calibration.poses import DEFAULT_MARGIN_MM, METHODS, generate_poses
from calibration.samples import write_poses_csv
from hil.cli.options import add_force, add_geometry
from hil.cli.outputs import OutputPlan
from kinematics import load_geometry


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
    poses.add_argument("--index", default="nai", choices=INDEX_KINDS,
                       help="what coordinate exchange maximises (default nai)")
    poses.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM,
                       help="stroke margin in mm every reading keeps (default %(default)s)")
    poses.add_argument("--model", default="48", help="parameters the figures refer to (default 48)")
    poses.add_argument("-o", "--output", required=True, help="poses CSV to write")
    add_force(poses)
    poses.set_defaults(run=run_poses)


def run_poses(args: argparse.Namespace) -> int:
    """Generate the poses, print their figures, write the CSV."""
    OutputPlan().read(args.geometry).write(args.output, "poses CSV").check(args.force)
    geometry = load_geometry(args.geometry)
    rng = np.random.default_rng(args.seed)
    poses = generate_poses(args.method, geometry, args.n, rng, args.index, args.model, args.margin)
    write_poses_csv(args.output, poses)
    print(f"{args.method}: {pose_set_figures(geometry, poses, args.model).describe()}")
    print(f"wrote {args.output}")
    return 0
