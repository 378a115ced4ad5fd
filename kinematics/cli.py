"""`stewart ik` and `stewart fk`: one pose or one set of readings, on any geometry file (mm, degrees)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import numpy as np

from kinematics.errors import FKError, GeometryError
from kinematics.fk import forward_kinematics
from kinematics.geometry import default_geometry_path, load_geometry
from kinematics.ik import inverse_kinematics
from kinematics.jacobian import scaled_condition
from kinematics.pose import pose_from_display, pose_to_display

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


def six_numbers(text: str) -> list[float]:
    """argparse type: six comma-separated numbers."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not six comma-separated numbers") from None
    if len(values) != 6 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected six finite comma-separated numbers, got '{text}'")
    return values


def build_parser() -> argparse.ArgumentParser:
    """Parser for `stewart ik` and `stewart fk`."""
    parser = argparse.ArgumentParser(prog="stewart", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--geometry", default=str(default_geometry_path()),
                        help="geometry TOML file (default: the shipped configs/default.toml)")
    common.add_argument("--json", action="store_true", help="print one JSON object")
    ik = sub.add_parser("ik", parents=[common], help="pose -> six sensor readings",
                        description="Six sensor readings (mm) for a pose. Negative first value: --pose=-10,0,...")
    ik.add_argument("--pose", type=six_numbers, required=True, metavar="x,y,z,roll,pitch,yaw",
                    help="platform pose in the base frame, mm and degrees")
    fk = sub.add_parser("fk", parents=[common], help="six sensor readings -> pose",
                        description="Pose (mm, degrees) from six sensor readings (mm), by Newton–Raphson.")
    fk.add_argument("--readings", type=six_numbers, required=True, metavar="s1,...,s6", help="sensor readings, mm")
    fk.add_argument("--guess", type=six_numbers, metavar="x,y,z,roll,pitch,yaw",
                    help="start pose, mm and degrees (default: the workspace home)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `stewart ik|fk ...`; returns 0, or 1 with a message on stderr when the pose or readings are bad."""
    args = build_parser().parse_args(argv)
    try:
        geometry = load_geometry(args.geometry)
    except GeometryError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    if args.command == "ik":
        pose = pose_from_display(args.pose)
        result = inverse_kinematics(geometry, pose)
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
    guess = None if args.guess is None else pose_from_display(args.guess)
    try:
        pose = forward_kinematics(geometry, np.array(args.readings), guess)
    except FKError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    shown = pose_to_display(pose)
    if args.json:
        print(json.dumps({"pose": dict(zip(AXES, shown.tolist(), strict=True)), "units": "mm, degrees",
                          "condition": scaled_condition(geometry, pose)}))
    else:
        units = ("mm", "mm", "mm", "deg", "deg", "deg")
        for axis, value, unit in zip(AXES, shown, units, strict=True):
            print(f"{axis:>5} = {value:.9f} {unit}")
    return 0
