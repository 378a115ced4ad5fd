"""`stewart export RUN.mcap --csv SAMPLES.csv`: the calibration samples of a log, for other tools."""

from __future__ import annotations

import argparse
from typing import Any

from calibration.errors import CalibrationError
from calibration.samples import write_samples_csv
from hil import logformat as fmt
from hil.cli.options import add_force
from hil.cli.outputs import OutputPlan


def add_subparser(subparsers: Any) -> None:
    """Register `export`."""
    parser = subparsers.add_parser("export", help="write the calibration samples of a log as CSV",
                                   description=__doc__)
    parser.add_argument("log", help="an MCAP log written by 'stewart run' (a truncated one is read up to the damage)")
    parser.add_argument("--csv", required=True, help="the samples CSV to write (s1..s6, x..yaw, covariance, "
                                                     "balls, pose_id; mm and degrees)")
    add_force(parser)
    parser.set_defaults(run=run_export)


def run_export(args: argparse.Namespace) -> int:
    """Read the samples topic of the log and write them as CSV; 1 when the log holds none."""
    OutputPlan().read(args.log).write(args.csv, "samples CSV").check(args.force)
    contents = fmt.read_log(args.log, [fmt.TOPIC_SAMPLES])
    samples = fmt.samples_from_messages(contents.topic(fmt.TOPIC_SAMPLES))
    if len(samples) == 0:
        raise CalibrationError(f"{args.log}: the log holds no calibration samples. Fix: run a campaign first")
    write_samples_csv(args.csv, samples)
    note = f" (the log is damaged or unfinished: {contents.damage}; samples before it kept)" if contents.damage else ""
    print(f"{args.csv}: {len(samples)} samples from {args.log}{note}")
    return 0
