"""Options that several subcommands share, declared once, and the argparse types for numbers."""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from drivers.canopen import protocol as cp
from drivers.cmm import IppSettings
from kinematics import default_geometry_path

_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


def six_numbers(text: str) -> list[float]:
    """argparse type: six comma-separated finite numbers."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not six comma-separated numbers") from None
    if len(values) != 6 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected six finite comma-separated numbers, got '{text}'")
    return values


def csv_list(kind: type, choices: Sequence[Any] | None = None) -> Any:
    """argparse type: a comma-separated list of `kind`, each one of `choices` when given."""
    def parse(text: str) -> list[Any]:
        try:
            values = [kind(v.strip()) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a comma-separated list of {kind.__name__}") from None
        bad = [v for v in values if choices is not None and v not in choices]
        if bad or not values:
            raise argparse.ArgumentTypeError(f"'{text}': choose from {', '.join(str(c) for c in choices or [])}")
        return values
    return parse


def add_geometry(parser: argparse.ArgumentParser, what: str = "geometry TOML used for FK and IK") -> None:
    """--geometry FILE, defaulting to the shipped configs/default.toml."""
    parser.add_argument("--geometry", default=str(default_geometry_path()),
                        help=f"{what} (default: the shipped configs/default.toml)")


def add_force(parser: argparse.ArgumentParser) -> None:
    """--force: replace existing results (never an input of the same command)."""
    parser.add_argument("--force", action="store_true",
                        help="replace output files that already exist (an input file is never replaced)")


def add_progress(parser: argparse.ArgumentParser) -> None:
    """--no-progress: no progress bars."""
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_live(parser: argparse.ArgumentParser) -> None:
    """--live [PORT] and --live-host: serve the run to Foxglove over WebSocket while it goes."""
    parser.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the topics live to Foxglove (WebSocket, default port 8765; 0 = any free port)")
    parser.add_argument("--live-host", default="127.0.0.1",
                        help="address the live view binds to (default 127.0.0.1: this machine only)")


def value_options(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of `parser` and its subparsers that takes one value."""
    found: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found |= value_options(sub)
        elif action.option_strings and action.nargs is None and not isinstance(
                action, argparse._StoreConstAction | argparse._StoreTrueAction | argparse._CountAction):
            found.update(s for s in action.option_strings if s.startswith("--"))
    return found


def join_negative_values(argv: Sequence[str], options: set[str]) -> list[str]:
    """`--pose -12.5,3,...` -> `--pose=-12.5,3,...`: argparse reads a leading minus as a new option."""
    out: list[str] = []
    items = list(argv)
    i = 0
    while i < len(items):
        if items[i] in options and i + 1 < len(items) and _NEGATIVE_VALUE.match(items[i + 1]):
            out.append(f"{items[i]}={items[i + 1]}")
            i += 2
        else:
            out.append(items[i])
            i += 1
    return out


def add_can(group: Any) -> None:
    """The CAN side of the platform: python-can interface, channel and bit rate, and the rig file."""
    group.add_argument("--can-interface", help="python-can interface (slcan, socketcan, pcan, kvaser, ...); one per "
                                               "channel, comma-separated, if they differ (default: the rig file's)")
    group.add_argument("--can-channel", help="python-can channel (/dev/ttyACM0, can0, ...); a rig of several buses: "
                                             "one per bus in the rig file's order, e.g. can0,can1 (default: the rig "
                                             "file's [[rig.bus]] channel keys; one channel: all buses share it)")
    group.add_argument("--can-bitrate", type=int, default=cp.BITRATE, help="CAN bit rate (default 1000000)")


def add_rig(group: Any) -> None:
    """--rig: the devices on the bus (node ids, device files); with --sim the simulator impersonates them."""
    group.add_argument("--rig", help="rig file: each leg's encoder and drive node id and device file (EDS/DCF), "
                                     "checked at start-up; with --sim the simulator impersonates those devices "
                                     "(default: our own legs)")


def add_ipp(parser: argparse.ArgumentParser) -> None:
    """The options of an I++ DME CMM (--cmm ipp://HOST:PORT): tool, homing, ball radius, points per ball."""
    group = parser.add_argument_group("I++ DME CMM (--cmm ipp://HOST:PORT)")
    group.add_argument("--cmm-tool", default=None, metavar="NAME",
                       help="the probe to use, as the CMM's EnumTools names it (default: the first that is not "
                            "NoTool or RefTool)")
    group.add_argument("--cmm-home", action="store_true",
                       help="let stewart home the CMM when it is not homed (the machine then moves on its own; "
                            "default: stop and ask)")
    group.add_argument("--cmm-points", type=int, default=IppSettings.points, metavar="N",
                       help=f"points probed per ball: the pole and N-1 around it (default {IppSettings.points}, "
                            "at least 4)")
    group.add_argument("--cmm-ball-radius", type=float, default=IppSettings.ball_radius_mm, metavar="MM",
                       help=f"tooling ball radius in mm (default {IppSettings.ball_radius_mm:g})")


def ipp_settings(args: argparse.Namespace, parser_error: Any) -> IppSettings:
    """IppSettings from the options of add_ipp; a usage error for values out of range."""
    if args.cmm_points < 4:
        parser_error("--cmm-points must be 4 or more: a sphere has four unknowns")
    if not (np.isfinite(args.cmm_ball_radius) and args.cmm_ball_radius > 0):
        parser_error("--cmm-ball-radius must be a positive number of mm")
    return IppSettings(tool=args.cmm_tool, home=args.cmm_home, points=args.cmm_points,
                       ball_radius_mm=args.cmm_ball_radius)


def add_rate_and_bus_budget(parser: argparse.ArgumentParser) -> None:
    """`--rate HZ` of the loop and `--bus-budget PCT`: the highest worst-case load a CAN bus may have at that rate."""
    from drivers.canopen import DEFAULT_BUDGET_PCT
    from hil.loop import ControllerConfig

    parser.add_argument("--rate", type=float, default=ControllerConfig.rate_hz,
                        help=f"loop rate in Hz (default {ControllerConfig.rate_hz:g}, up to 1000; refused if it loads a "
                             "CAN bus over --bus-budget)")
    parser.add_argument("--bus-budget", type=float, default=DEFAULT_BUDGET_PCT, metavar="PCT",
                        help=f"refuse a rate that loads any CAN bus above PCT %% worst case (default "
                             f"{DEFAULT_BUDGET_PCT:g}; docs/can-protocol.md, 'Bus load')")


def check_loop_options(args: argparse.Namespace, parser_error: Any) -> None:
    """The loop's options that `run` and `follow` share: --rate, --speed, --time-scale and --bus-budget in range."""
    if not 1.0 <= args.rate <= 1000.0:
        parser_error("--rate must be within 1..1000 Hz")
    if not 0.0 < args.speed <= 1.0:
        parser_error("--speed must be within (0, 1]")
    if not 1.0 <= args.time_scale <= 100.0:
        parser_error("--time-scale must be within 1..100")
    if not 0.0 < args.bus_budget <= 100.0:
        parser_error("--bus-budget must be within (0, 100] %")
