"""`stewart ik` and `stewart fk`: one pose or one set of readings, on any geometry file (mm, degrees)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from hil.cli.options import add_geometry, six_numbers
from kinematics import (
    forward_kinematics,
    inverse_kinematics,
    load_geometry,
    pose_from_display,
    pose_to_display,
    scaled_condition,
)

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


def add_subparser(subparsers: Any) -> None:
    """Register `ik` and `fk`."""
    ik = subparsers.add_parser("ik", help="inverse kinematics: pose -> six sensor readings",
                               description="Six sensor readings (mm) for a pose (mm, degrees).")
    ik.add_argument("--pose", type=six_numbers, required=True, metavar="x,y,z,roll,pitch,yaw",
                    help="platform pose in the base frame, mm and degrees (negative values are fine)")
    fk = subparsers.add_parser("fk", help="forward kinematics: six sensor readings -> pose",
                               description="Pose (mm, degrees) from six sensor readings (mm), by Newton–Raphson.")
    fk.add_argument("--readings", type=six_numbers, required=True, metavar="s1,...,s6", help="sensor readings, mm")
    fk.add_argument("--guess", type=six_numbers, metavar="x,y,z,roll,pitch,yaw",
                    help="start pose, mm and degrees (default: the workspace home)")
    for parser in (ik, fk):
        add_geometry(parser, "geometry TOML file")
        parser.add_argument("--json", action="store_true", help="print one JSON object")
    ik.set_defaults(run=run_ik)
    fk.set_defaults(run=run_fk)


def run_ik(args: argparse.Namespace) -> int:
    """Print the six readings of a pose; 1 when a reading is outside its stroke."""
    geometry = load_geometry(args.geometry)
    result = inverse_kinematics(geometry, pose_from_display(args.pose))
    readings, within = result.readings[0], result.within_stroke[0]
    if args.json:
        print(json.dumps({"readings_mm": readings.tolist(), "lengths_mm": result.lengths[0].tolist(),
                          "within_stroke": within.tolist()}))
    else:
        for i in range(6):
            flag = "" if within[i] else f"  OUTSIDE stroke [{geometry.stroke[i, 0]:g}, {geometry.stroke[i, 1]:g}]"
            print(f"s{i + 1} = {readings[i]:.6f} mm{flag}")
    if not within.all():
        print("error: the pose needs readings outside the stroke; it is not reachable", file=sys.stderr)
        return 1
    return 0


def run_fk(args: argparse.Namespace) -> int:
    """Print the pose of six readings."""
    geometry = load_geometry(args.geometry)
    guess = None if args.guess is None else pose_from_display(args.guess)
    pose = forward_kinematics(geometry, np.array(args.readings), guess)
    shown = pose_to_display(pose)
    if args.json:
        print(json.dumps({"pose": dict(zip(AXES, shown.tolist(), strict=True)), "units": "mm, degrees",
                          "condition": scaled_condition(geometry, pose)}))
    else:
        units = ("mm", "mm", "mm", "deg", "deg", "deg")
        for axis, value, unit in zip(AXES, shown, units, strict=True):
            print(f"{axis:>5} = {value:.9f} {unit}")
    return 0
