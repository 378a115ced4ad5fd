"""`stewart demo`: the whole job on the embedded simulator, end to end (see hil/demo.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.cli.options import add_force, add_live, add_progress
from hil.cli.outputs import check_output_folder
from hil.demo import OUTPUT_FILES, run_demo
from hil.realtime import DEFAULT_PRIORITY
from hil.view import open_live_view


def add_subparser(subparsers: Any) -> None:
    """Register `demo`."""
    parser = subparsers.add_parser(
        "demo", help="end-to-end simulated calibration: campaign, identification, validation, report",
        description="The whole job on the embedded simulator: a calibration campaign over CAN with a CMM, "
                    "identification of the 42- and 48-parameter models from the MCAP log, and validation by "
                    "driving fresh poses with each model. Writes its files into --out.")
    parser.add_argument("--poses", type=int, default=120, help="calibration poses (default 120)")
    parser.add_argument("--validation", type=int, default=12, help="validation poses per model (default 12)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulator's true geometry (default 0)")
    parser.add_argument("--out", default="demo-out", help="output folder (default ./demo-out)")
    parser.add_argument("--realtime", type=int, default=DEFAULT_PRIORITY, metavar="PRIO",
                        help=f"SCHED_FIFO priority of controller and sim (default {DEFAULT_PRIORITY}; 0 = off)")
    add_live(parser)
    add_force(parser)
    add_progress(parser)
    parser.set_defaults(run=run_demo_command)


def run_demo_command(args: argparse.Namespace) -> int:
    """Run the demo and print the Table 4/5 reports."""
    if args.poses < 8 or args.validation < 1:
        print("error: --poses must be at least 8 (48 parameters) and --validation at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    check_output_folder(out, OUTPUT_FILES, args.force)
    try:
        with open_live_view(args.live_host, args.live) as live:
            report = run_demo(out, args.poses, args.seed, args.validation, not args.no_progress, args.realtime, live)
    except RuntimeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print()
    for model in ("48", "42"):
        print(report["tables"][model])
        print()
    print(f"48-model position error after/before: {report['position_rms_ratio_48']:.4f} "
          f"({1 / report['position_rms_ratio_48']:.1f}x better); total {report['timings_s']['total_s']:.0f} s")
    print(f"files in {args.out}: {', '.join(OUTPUT_FILES)}")
    return 0
