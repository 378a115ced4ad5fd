"""`stewart export RUN.mcap [--csv SAMPLES.csv] [--can FRAMES.blf]`: what a log holds, for other tools.

--csv writes the calibration samples; --can writes every CAN frame of /can/rx and /can/tx through python-can's
writers, in the format of the suffix (.blf, .asc, .log for candump, .csv, .trc, .mf4 with asammdf).
"""

from __future__ import annotations

import argparse
from typing import Any

from calibration.errors import CalibrationError
from calibration.samples import write_samples_csv
from hil import logformat as fmt
from hil.canlog import CAN_SUFFIXES, CanExportError, frames_from_log, write_can_log
from hil.cli.options import add_force
from hil.cli.outputs import OutputPlan


def add_subparser(subparsers: Any) -> None:
    """Register `export`."""
    parser = subparsers.add_parser("export", help="write the samples of a log as CSV, its CAN frames as a CAN log",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", help="an MCAP log written by 'stewart run' (a truncated one is read up to the damage)")
    parser.add_argument("--csv", help="the samples CSV to write (s1..s6, x..yaw, covariance, balls, pose_id; mm and "
                                      "degrees)")
    parser.add_argument("--can", metavar="FRAMES", help=f"the CAN log to write ({', '.join(CAN_SUFFIXES)})")
    add_force(parser)
    parser.set_defaults(run=run_export, error=parser.error)


def run_export(args: argparse.Namespace) -> int:
    """Write the samples and/or the CAN frames of the log; 1 when the log holds none."""
    if not (args.csv or args.can):
        args.error("give --csv SAMPLES.csv, --can FRAMES.blf, or both")
    OutputPlan().read(args.log).write(args.csv, "samples CSV").write(args.can, "CAN log").check(args.force)
    topics = [t for t, wanted in ((fmt.TOPIC_SAMPLES, args.csv), (fmt.TOPIC_CAN_RX, args.can),
                                  (fmt.TOPIC_CAN_TX, args.can)) if wanted]
    contents = fmt.read_log(args.log, topics)
    note = f" (the log is damaged or unfinished: {contents.damage}; what came before it is kept)" \
        if contents.damage else ""
    if args.csv:
        samples = fmt.samples_from_messages(contents.topic(fmt.TOPIC_SAMPLES))
        if len(samples) == 0:
            raise CalibrationError(f"{args.log}: the log holds no calibration samples. Fix: run a campaign first")
        write_samples_csv(args.csv, samples)
        print(f"{args.csv}: {len(samples)} samples from {args.log}{note}")
    if args.can:
        frames = frames_from_log(contents)
        if not frames:
            raise CanExportError(f"{args.log}: the log holds no CAN frames. Fix: give a log written by 'stewart run'")
        count = write_can_log(args.can, frames)
        print(f"{args.can}: {count} CAN frames from {args.log}{note}")
    return 0
