"""`stewart rig check`: what a rig file's devices will load each CAN bus with at a loop rate.

    stewart rig check [RIG.toml] [--rate HZ] [--bus-budget PCT]

Prints the load of each bus (the frames the nodes send after the start-up, worst-case bit stuffing) and
refuses (exit 1, one line naming the bus and the fixes) a rate that puts any bus over the budget.
"""

from __future__ import annotations

import argparse
from typing import Any

from drivers.canopen import check_budget, describe_loads
from hil.bus_load import planned_loads
from hil.cli.options import add_rate_and_bus_budget


def add_subparser(subparsers: Any) -> None:
    """Register `rig` and its `check`."""
    parser = subparsers.add_parser("rig", help="check a rig file: the load of each CAN bus at a loop rate",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="rig_command", metavar="COMMAND", required=True)
    check = commands.add_parser("check", help="the load of each bus at --rate; exit 1 if one is over the budget",
                                description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    check.add_argument("rig", nargs="?", metavar="RIG.toml", help="rig file (default: our own legs)")
    add_rate_and_bus_budget(check)
    check.set_defaults(run=check_command, error=check.error)


def check_command(args: argparse.Namespace) -> int:
    """Print each bus's load; BusBudgetError (exit 1 through the error funnel) if one is over the budget."""
    if not 1.0 <= args.rate <= 1000.0:
        args.error("--rate must be within 1..1000 Hz")
    if not 0.0 < args.bus_budget <= 100.0:
        args.error("--bus-budget must be within (0, 100] %")
    rig, loads = planned_loads(args.rig, args.rate)
    print(f"{args.rig or 'our own legs'} ({rig.name}): {len(loads)} bus{'es' if len(loads) > 1 else ''} at "
          f"{args.rate:g} Hz, budget {args.bus_budget:g} %")
    for line in describe_loads(loads, rig):
        print(line)
    check_budget(loads, args.bus_budget, rig)
    print(f"within the budget: highest {max(b.percent for b in loads):.1f} % (at most "
          f"{min(b.max_rate_hz(args.bus_budget) for b in loads):.0f} Hz)")
    return 0
