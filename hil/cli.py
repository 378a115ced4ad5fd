"""The `stewart` command: one entry point, one subcommand per module, each with `main(argv)`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module that defines main(argv) and build_parser(), one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "ik": ("kinematics.cli", "inverse kinematics: pose -> six sensor readings"),
    "fk": ("kinematics.cli", "forward kinematics: six sensor readings -> pose"),
    "sim": ("sim_backend.cli", "simulated hexapod (CAN legs, CMM on a pty) as its own process"),
    "calibrate": ("calibration.cli", "identify kinematic parameters from samples, write a calibrated geometry"),
    "poses": ("calibration.cli", "generate calibration poses (factorial, random, coordinate exchange)"),
    "study": ("calibration.cli", "the paper's §5.1 calibration simulation study (Tables 1-3)"),
    "demo": ("hil.demo", "end-to-end simulated calibration: campaign, identification, validation, report"),
    "export": ("hil.export", "write the calibration samples of a log as CSV"),
    "run": ("hil.run", "drive the platform through a calibration campaign and log it to MCAP"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stewart",
        description="HIL controller, MCAP logger and kinematic calibrator for hydraulic Stewart platforms.",
        epilog="Run 'stewart COMMAND --help' for the options of one command.",
    )
    parser.add_argument("command", choices=sorted(SUBCOMMANDS), metavar="COMMAND",
                        help="one of: " + ", ".join(f"{n} ({h})" for n, (_, h) in sorted(SUBCOMMANDS.items())))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch `stewart COMMAND ...` to the subcommand's own `main(argv)`; returns the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        _top_parser().parse_args([name])  # prints the choices and exits with 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    result: int = module.main([name, *rest])
    return result


if __name__ == "__main__":
    sys.exit(main())
