"""`stewart export RUN.mcap --csv SAMPLES.csv`: the calibration samples of a log, for other tools."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from calibration.errors import CalibrationError
from calibration.samples import write_samples_csv
from hil import logformat as fmt


def build_parser() -> argparse.ArgumentParser:
    """Parser of `stewart export`."""
    parser = argparse.ArgumentParser(prog="stewart export", description=__doc__)
    parser.add_argument("command", help=argparse.SUPPRESS)
    parser.add_argument("log", help="an MCAP log written by 'stewart run' (a truncated one is read up to the damage)")
    parser.add_argument("--csv", required=True, help="the samples CSV to write (s1..s6, x..yaw, covariance, "
                                                     "balls, pose_id; mm and degrees)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `stewart export`; 0 on success, 1 with a message when the log holds no samples."""
    args = build_parser().parse_args(argv)
    try:
        contents = fmt.read_log(args.log, [fmt.TOPIC_SAMPLES])
        samples = fmt.samples_from_messages(contents.topic(fmt.TOPIC_SAMPLES))
        if len(samples) == 0:
            raise CalibrationError(f"{args.log}: the log holds no calibration samples. Fix: run a campaign first")
        write_samples_csv(args.csv, samples)
    except (fmt.LogFormatError, CalibrationError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    note = f" (the log is damaged or unfinished: {contents.damage}; samples before it kept)" if contents.damage else ""
    print(f"{args.csv}: {len(samples)} samples from {args.log}{note}")
    return 0
