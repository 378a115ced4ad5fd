"""The `stewart` command: one parser, one `add_subparser(subparsers)` per command module, one error funnel.

Every command module registers its parser with `set_defaults(run=...)`; `run(args) -> int` calls library
functions only. The project's own errors end here as one `error: ...` line (exit 1), never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import can

from calibration.errors import CalibrationError
from drivers.errors import DriverError
from hil.campaign import CampaignError
from hil.cli import accuracy, calibrate, cmm, demo, export, follow, ik_fk, poses, rig, run, sim, study
from hil.cli.options import join_negative_values, value_options
from hil.cli.outputs import OutputError
from hil.follow import FollowError
from hil.log import CanExportError
from hil.log.format import LogFormatError
from hil.loop import ControllerError
from hil.session import SessionError
from hil.view import LiveViewError
from kinematics import KinematicsError

COMMAND_MODULES = (ik_fk, sim, rig, run, follow, cmm, calibrate, accuracy, export, poses, study, demo)
# The errors a user can cause (a file, a device, a setting): one line with the fix. Anything else is a bug.
EXPECTED_ERRORS = (KinematicsError, CalibrationError, DriverError, LogFormatError, SessionError, CampaignError,
                   ControllerError, OutputError, CanExportError, FollowError, LiveViewError, can.CanError, OSError, ValueError)


def build_parser() -> argparse.ArgumentParser:
    """The parser of `stewart` with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="stewart",
        description="HIL controller, MCAP logger and kinematic calibrator for hydraulic Stewart platforms.",
        epilog="Run 'stewart COMMAND --help' for the options of one command.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        module.add_subparser(subparsers)
    return parser


def error_line(error: BaseException) -> str:
    """The one line a user sees for an expected error."""
    if isinstance(error, OSError) and error.strerror and not isinstance(error, can.CanError):
        where = f"{error.filename}: " if error.filename else ""
        return f"error: {where}{error.strerror}. Fix: check the path, the device and their permissions"
    return f"error: {error}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run `stewart COMMAND ...`; returns the exit code (0 ok, 1 error, 2 usage, 3 interrupted)."""
    parser = build_parser()
    args_in = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(join_negative_values(args_in, value_options(parser)))
    try:
        code: int = args.run(args)
    except EXPECTED_ERRORS as error:
        print(error_line(error), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 3
    return code
