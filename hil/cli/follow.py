"""`stewart follow`: the platform follows a pose stream over UDP, or plays a trajectory file (docs/follow.md).

    stewart follow --udp 127.0.0.1:25000 [--feedback 127.0.0.1:25001] (--sim | --can-interface I --can-channel C)
                   -o RUN.mcap
    stewart follow --file TRAJ.csv [--loop] --sim -o RUN.mcap

Datagrams "STWP" in (64 bytes: sequence, sender time, x y z mm, roll pitch yaw deg), "STWM" back every cycle (the
measured pose, the state code, the sequence followed). It binds on this machine only unless given another
address (0.0.0.0 serves every host). SIGINT/SIGTERM: brake to rest on the path, the drives hold, the log closes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any

from hil.bus_load import announce_and_check
from hil.cli.options import (
    add_can,
    add_force,
    add_geometry,
    add_live,
    add_rate_and_bus_budget,
    add_rig,
    check_loop_options,
)
from hil.cli.outputs import OutputPlan
from hil.follow import FollowSettings, bind_udp, load_trajectory, parse_address, run_follow
from hil.loop import ControllerConfig
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.session import Endpoints, SimProcess, resolve_can
from hil.view import SCENE_RATE_HZ, open_live_view
from kinematics import load_geometry

MAX_PREDICT_S = 0.05


def add_subparser(subparsers: Any) -> None:
    """Register `follow`."""
    parser = subparsers.add_parser("follow", help="follow a streamed pose (UDP) or play a trajectory file, "
                                                  "with feedback, limits and a watchdog; log to MCAP",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_argument_group("what to follow (one of)")
    source.add_argument("--udp", metavar="HOST:PORT",
                        help="receive samples here (127.0.0.1: this machine only; 0.0.0.0: every host; port 0: any "
                             "free port, printed at the start)")
    source.add_argument("--file", metavar="TRAJ.csv",
                        help="play this trajectory: t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg, times "
                             "increasing; it starts with a move to the first sample")
    source.add_argument("--loop", action="store_true", help="with --file: play it again and again")
    parser.add_argument("--feedback", metavar="HOST:PORT", help="send the feedback datagram of every cycle here")
    parser.add_argument("--stream-timeout", type=float, default=0.05, metavar="S",
                        help="no sample for this long: brake to rest on the path and hold (default 0.05 s)")
    parser.add_argument("--predict", type=float, default=0.0, metavar="S",
                        help=f"extrapolate each sample to the cycle's time from the last two, at most S seconds "
                             f"ahead (default 0: off; at most {MAX_PREDICT_S:g})")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after following this long (default: until SIGINT/SIGTERM or the file's end)")
    add_geometry(parser, "geometry TOML used for FK and IK (a calibrated one from 'stewart calibrate' works)")
    parser.add_argument("-o", "--output", required=True, help="the MCAP log to write")
    target = parser.add_argument_group("platform (one of)")
    target.add_argument("--sim", action="store_true", help="the embedded simulator in its own process (slcan-pty)")
    target.add_argument("--sim-seed", type=int, default=0, help="seed of the simulator's true geometry")
    target.add_argument("--sim-bus-timing", action="store_true",
                        help="with --sim: the simulator keeps the wire's time (stewart sim --bus-timing)")
    add_can(target)
    add_rig(target)
    add_rate_and_bus_budget(parser)
    parser.add_argument("--speed", type=float, default=1.0, metavar="FRACTION",
                        help="the motion limits times this fraction (velocities; accelerations by its square)")
    parser.add_argument("--realtime", type=int, default=DEFAULT_PRIORITY, metavar="PRIO",
                        help=f"SCHED_FIFO priority of the controller (and of --sim) (default {DEFAULT_PRIORITY}; "
                             "0 = normal scheduling)")
    parser.add_argument("--time-scale", type=float, default=1.0, metavar="F",
                        help="every time bound F times longer, for a slow host (default 1)")
    parser.add_argument("--scene-rate", type=float, default=SCENE_RATE_HZ,
                        help=f"rate of the 3D scene on /scene in Hz (default {SCENE_RATE_HZ:g}; 0 = none)")
    add_live(parser)
    add_force(parser)
    parser.set_defaults(run=follow_command, error=parser.error)


def follow_command(args: argparse.Namespace) -> int:
    """Follow until a signal, --duration or the file's end; print the summary line. 0 when it ended cleanly."""
    parser_error = args.error
    if (args.udp is None) == (args.file is None):
        parser_error("give one of --udp HOST:PORT or --file TRAJ.csv")
    if args.loop and args.file is None:
        parser_error("--loop plays a --file again; it needs --file")
    if not args.sim:  # the rig file may name each bus's interface and channel
        args.can_interface, args.can_channel = resolve_can(args.can_interface, args.can_channel, args.rig)
    if not args.sim and not (args.can_interface and args.can_channel):
        parser_error("give --sim, or both --can-interface and --can-channel (or interface and channel in the rig "
                     "file's [[rig.bus]] tables)")
    check_loop_options(args, parser_error)
    if not 0.0 < args.stream_timeout <= 10.0:
        parser_error("--stream-timeout must be within (0, 10] s")
    if not 0.0 <= args.predict <= MAX_PREDICT_S:
        parser_error(f"--predict must be within [0, {MAX_PREDICT_S:g}] s: extrapolation is only safe a little ahead")
    if args.duration is not None and not args.duration > 0:
        parser_error("--duration must be a positive number of seconds")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    OutputPlan().read(args.geometry, args.file, args.rig).write(args.output, "follow log").check(args.force)
    geometry = load_geometry(args.geometry)
    trajectory = load_trajectory(args.file) if args.file else None
    feedback = parse_address(args.feedback, "--feedback") if args.feedback else None
    announce_and_check(args.rig, args.rate, args.bus_budget, None if args.sim else args.can_bitrate,  # before any bus
                       channels=None if args.sim else len(args.can_channel.split(",")))  # the sim: one per bus
    sock = bind_udp(*parse_address(args.udp, "--udp"), what="--udp") if args.udp else None  # before the sim
    settings = FollowSettings(sock=sock, feedback=feedback, trajectory=trajectory, loop=args.loop,
                              stream_timeout_s=args.stream_timeout, predict_s=args.predict,
                              duration_s=args.duration, scene_hz=args.scene_rate)
    config = ControllerConfig(rate_hz=args.rate).slowed(args.time_scale).at_speed(args.speed)
    scheduling = enable_realtime(args.realtime)
    sim: SimProcess | None = None
    try:
        with contextlib.ExitStack() as stack:
            live = stack.enter_context(open_live_view(args.live_host, args.live))
            if args.sim:
                sim = SimProcess(seed=args.sim_seed, geometry=args.geometry,
                                 extra_args=("--realtime", str(args.realtime), *(("--rig", args.rig) if args.rig else ()),
                                             *(("--bus-timing",) if args.sim_bus_timing else ())))
                endpoints = dataclasses.replace(stack.enter_context(sim), rig=args.rig)
            else:
                endpoints = Endpoints(args.can_interface, args.can_channel, args.can_bitrate, "", rig=args.rig)
            report = run_follow(endpoints, geometry, settings, Path(args.output), config, args.geometry, live,
                                args.time_scale, on_ready=lambda line: print(line, flush=True))
    finally:
        if sock is not None:
            sock.close()
    print(f"scheduling: {scheduling}")
    print(f"{args.output}: {report.cycles} cycles, {report.feedback_sent} feedbacks, "
          f"{report.stream_losses} stream losses; end state {report.state}"
          + (f" ({report.fault})" if report.fault else ""))
    print(report.summary(), flush=True)
    for line in sim.wire_lines if sim is not None else ():
        print(f"simulator's wire (real stuff bits): {line}", flush=True)
    if report.fault:
        print(f"error: the platform stopped: {report.fault}", file=sys.stderr)
        return 1
    return 0
