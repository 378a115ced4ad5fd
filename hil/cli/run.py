"""`stewart run`: the calibration campaign on the real platform or on the embedded simulator.

    stewart run --poses POSES.csv [--geometry G] (--sim | --can-interface I --can-channel C --cmm PORT) -o RUN.mcap
    stewart run --resume RUN.mcap [...]          # continue an interrupted campaign
    stewart run --cmm ipp://HOST:PORT --cmm-frame x,y,z,roll,pitch,yaw [--cmm-tool NAME] [--cmm-home] ...
    stewart run --sim --sim-cmm ipp ...          # the simulator's CMM as an I++ DME server

The log is never replaced unasked: an existing -o file needs --resume (continue it) or --force (replace it).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from calibration.accuracy import accuracy_summary, predict_accuracy
from drivers.cmm import is_ipp, read_balls_file
from hil.bus_load import announce_and_check
from hil.campaign import CampaignConfig
from hil.cli.options import (
    add_can,
    add_force,
    add_geometry,
    add_ipp,
    add_live,
    add_progress,
    add_rate_and_bus_budget,
    add_rig,
    check_loop_options,
    ipp_settings,
    six_numbers,
)
from hil.cli.outputs import OutputPlan
from hil.log import format as fmt
from hil.loop import ControllerConfig
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.run import DEFAULT_POSES, check_plan, load_plan, plan_from_log, run_session
from hil.session import Endpoints, SimProcess, resolve_can
from hil.view import SCENE_RATE_HZ, open_live_view
from kinematics import Geometry, load_geometry
from sim_backend import CMM_KINDS


def add_subparser(subparsers: Any) -> None:
    """Register `run`."""
    parser = subparsers.add_parser("run", help="drive the platform through a calibration campaign, log it to MCAP",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", help="poses CSV: x,y,z,roll,pitch,yaw (mm, degrees) [,pose_id]; default: the "
                                         "shipped 120 coordinate-exchange poses (configs/poses-120.csv)")
    add_geometry(parser, "geometry TOML used for FK and IK (a calibrated one from 'stewart calibrate' works)")
    parser.add_argument("-o", "--output", help="the MCAP log to write (default: the --resume file)")
    parser.add_argument("--resume", help="continue the interrupted campaign of this log (it is kept aside)")
    target = parser.add_argument_group("platform (one of)")
    target.add_argument("--sim", action="store_true", help="the embedded simulator in its own process (slcan-pty)")
    target.add_argument("--sim-seed", type=int, default=0, help="seed of the simulator's true geometry")
    target.add_argument("--sim-truth", help="with --sim: write the simulator's true geometry here (evaluation only)")
    add_can(target)
    target.add_argument("--cmm", help="CMM port or pyserial URL (/dev/ttyUSB0, socket://host:port, spy://...), or "
                                      "an I++ DME server: ipp://HOST:PORT (?log=WIRE.txt writes the wire transcript)")
    target.add_argument("--sim-bus-timing", action="store_true",
                        help="with --sim: the simulator keeps the wire's time (frames take their bit time, "
                             "arbitrated by CAN id; stewart sim --bus-timing)")
    target.add_argument("--sim-cmm", choices=CMM_KINDS, default="serial",
                        help="with --sim: the simulator's CMM, serial (default) or ipp (an I++ DME server)")
    target.add_argument("--cmm-frame", metavar="x,y,z,roll,pitch,yaw|BALLS.toml",
                        help="I++ CMM: where the base is, roughly (a few mm): the base frame in the CMM frame in mm "
                             "and degrees, or a balls file of the base balls' rough CMM-frame centres (ids B1..); "
                             "with --sim the simulator's own rough guess is the default")
    add_rig(target)
    add_rate_and_bus_budget(parser)
    parser.add_argument("--speed", type=float, default=1.0, metavar="FRACTION",
                        help="moves at this fraction of the motion limits (velocities; accelerations by its square), "
                             "e.g. 0.2 for the first run on a new rig (default 1)")
    parser.add_argument("--ball-sigma", type=float, default=CampaignConfig.ball_sigma_mm,
                        help="CMM 1-sigma per coordinate in mm, for the pose covariances (default 0.005)")
    parser.add_argument("--realtime", type=int, default=DEFAULT_PRIORITY, metavar="PRIO",
                        help=f"SCHED_FIFO priority of the controller (and of --sim) (default {DEFAULT_PRIORITY}; "
                             "0 = normal scheduling)")
    limits = parser.add_argument_group("fault thresholds")
    limits.add_argument("--stale-cycles", type=int, default=ControllerConfig.stale_cycles,
                        help=f"stop after this many cycles without fresh readings (default {ControllerConfig.stale_cycles})")
    limits.add_argument("--max-stalled-fraction", type=float, default=ControllerConfig.max_stalled_fraction,
                        metavar="F", help="stop the platform, and say what to try, when host stalls held the loop "
                                          "up for more than this share of the last minute (default "
                                          f"{ControllerConfig.max_stalled_fraction:g})")
    limits.add_argument("--max-stalls-per-min", type=int, default=ControllerConfig.max_stalls_per_min,
                        help="... or when there were more host stalls than this in it "
                             f"(default {ControllerConfig.max_stalls_per_min})")
    limits.add_argument("--tracking-error", type=float, default=ControllerConfig.tracking_error_mm,
                        help=f"stop when a leg lags its set-point by more, mm (default {ControllerConfig.tracking_error_mm:g})")
    limits.add_argument("--time-scale", type=float, default=1.0, metavar="F",
                        help="every time bound (heartbeat timeout, host-stall budget, drive watchdog, start-up, drive "
                             "steps, hold set-points, settle and CMM timeouts) F times longer, for a slow host or an "
                             "emulator; bounds in cycles follow --rate (default 1)")
    parser.add_argument("--end-drives", choices=("hold", "disabled"), default="hold",
                        help="the drives' state at the end of the campaign: hold (HOLD, hydraulics on, holding the "
                             "last position; default) or disabled (DISABLED, valves fail-safe)")
    parser.add_argument("--fault-resets", type=int, default=0,
                        help="device faults the campaign may reset by itself, retrying the pose (default 0: a fault "
                             "stops the campaign; use --resume after fixing the cause). Host stalls need none: "
                             "they are ridden through")
    parser.add_argument("--scene-rate", type=float, default=SCENE_RATE_HZ,
                        help=f"rate of the 3D scene on /scene in Hz (default {SCENE_RATE_HZ:g}; 0 = none)")
    add_ipp(parser)
    add_live(parser)
    add_force(parser)
    add_progress(parser)
    parser.set_defaults(run=run_command, error=parser.error)


def cmm_guess(text: str | None, parser_error: Any) -> dict[str, Any]:
    """CampaignConfig fields from --cmm-frame: six numbers (mm, degrees) or a balls file of the base balls."""
    if text is None:
        return {}
    if text.endswith(".toml"):
        balls = read_balls_file(text)
        return {"cmm_base_guess": tuple((k, b.centre) for k, b in balls.items())}
    try:
        values = six_numbers(text)
    except argparse.ArgumentTypeError as exc:
        parser_error(f"--cmm-frame: {exc} (x,y,z in mm, roll,pitch,yaw in degrees), or a BALLS.toml")
    return {"cmm_frame_guess": (*values[:3], *np.radians(values[3:]).tolist())}


def accuracy_report(source: str, geometry: Geometry, poses: Any) -> str:
    """The predicted pose error over the plan's poses (mm, rad) when the geometry carries a covariance, else ""."""
    if geometry.covariance is None:
        return ""
    return f"{source}, at the plan's poses: {accuracy_summary(predict_accuracy(geometry, poses))}"


def run_command(args: argparse.Namespace) -> int:
    """Run or resume the campaign; 0 when it completed, 1 on errors, 3 when it was interrupted."""
    parser_error = args.error
    output = args.output or args.resume
    if not output:
        parser_error("give -o RUN.mcap (or --resume RUN.mcap)")
    if not args.sim:  # the rig file may name each bus's interface and channel
        args.can_interface, args.can_channel = resolve_can(args.can_interface, args.can_channel, args.rig)
    if not args.sim and not (args.can_interface and args.can_channel and args.cmm):
        parser_error("give --sim, or all of --can-interface, --can-channel and --cmm (interface and channel may come "
                     "from the rig file's [[rig.bus]] tables)")
    check_loop_options(args, parser_error)
    if not 0.0 < args.max_stalled_fraction <= 1.0:
        parser_error("--max-stalled-fraction must be within (0, 1]")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    ipp = ipp_settings(args, parser_error)
    guess = cmm_guess(args.cmm_frame, parser_error)
    if not args.sim and is_ipp(args.cmm) and not guess:
        parser_error("an I++ CMM must know roughly where the base is: give --cmm-frame x,y,z,roll,pitch,yaw (mm, "
                     "degrees: the base frame in the CMM frame, good to a few mm) or --cmm-frame BASE_BALLS.toml")
    plan = OutputPlan().read(args.geometry, args.poses, args.rig).write(args.sim_truth, "simulator's true geometry")
    if args.output and (args.resume is None or Path(args.output).resolve() != Path(args.resume).resolve()):
        plan.read(args.resume).write(args.output, "campaign log")
    plan.check(args.force, resume_hint=f"continue it with --resume {output}, or give --force to replace it")
    geometry = load_geometry(args.geometry)
    resume = Path(args.resume) if args.resume else None
    if args.poses:
        poses, pose_ids = load_plan(args.poses)
        check_plan(args.poses, poses, geometry)  # before anything starts: all of it or nothing
    elif resume is not None:
        poses, pose_ids = plan_from_log(fmt.read_log(resume, [fmt.TOPIC_SAMPLES]), str(resume))
    else:
        poses, pose_ids = load_plan(DEFAULT_POSES)
    announce_and_check(args.rig, args.rate, args.bus_budget, None if args.sim else args.can_bitrate,  # before any bus
                       channels=None if args.sim else len(args.can_channel.split(",")))  # the sim: one per bus
    scheduling = enable_realtime(args.realtime)
    sim: SimProcess | None = None
    with contextlib.ExitStack() as stack:
        live = stack.enter_context(open_live_view(args.live_host, args.live))
        if args.sim:
            sim = SimProcess(seed=args.sim_seed, truth=args.sim_truth, geometry=args.geometry,
                             extra_args=("--realtime", str(args.realtime), "--cmm", args.sim_cmm,
                                         *(("--rig", args.rig) if args.rig else ()),
                                         *(("--bus-timing",) if args.sim_bus_timing else ())))
            endpoints = dataclasses.replace(stack.enter_context(sim), rig=args.rig, ipp=ipp)
            if args.sim_cmm == "ipp" and not guess:  # the simulator's "tape measure": its frame, a few mm off
                guess = {"cmm_frame_guess": (*sim.info["cmm_frame_guess"][:3],
                                             *np.radians(sim.info["cmm_frame_guess"][3:]).tolist())}
        else:
            endpoints = Endpoints(args.can_interface, args.can_channel, args.can_bitrate, args.cmm, rig=args.rig,
                                  ipp=ipp)
        start = time.monotonic()
        report = run_session(endpoints, geometry, poses, pose_ids, Path(output), resume,
                             CampaignConfig(ball_sigma_mm=args.ball_sigma, fault_resets=args.fault_resets,
                                            **guess).slowed(args.time_scale),
                             ControllerConfig(rate_hz=args.rate, stale_cycles=args.stale_cycles,
                                              max_stalled_fraction=args.max_stalled_fraction,
                                              max_stalls_per_min=args.max_stalls_per_min,
                                              tracking_error_mm=args.tracking_error).slowed(args.time_scale).at_speed(args.speed),
                             progress=not args.no_progress, geometry_source=args.geometry, live=live,
                             scene_hz=args.scene_rate, time_scale=args.time_scale, end_drives=args.end_drives,
                             bus_budget_pct=args.bus_budget)
    result = report.result
    print(f"scheduling: {scheduling}")
    print(f"{output}: {len(result.taken) + report.carried_over} samples "
          f"({report.carried_over} carried over), {len(result.skipped)} skipped, "
          f"{time.monotonic() - start:.1f} s")
    if report.bus_load:
        print(report.bus_load)
    for line in sim.wire_lines if sim is not None else ():
        print(f"simulator's wire (real stuff bits): {line}")
    loop = report.loop
    if loop.get("stalls"):
        print(f"host stalls ridden through: {loop['stalls']} (longest {loop['longest_stall_ms']:.1f} ms), "
              f"{loop['poses_repeated']} measurements taken again")
    for pose_id, why in result.skipped.items():
        print(f"  pose {pose_id} skipped: {why}")
    accuracy = accuracy_report(args.geometry, geometry, poses)
    if accuracy:
        print(accuracy)
    if result.interrupted:
        print(f"interrupted: {result.interrupted}; continue with: stewart run --resume {output} ...", file=sys.stderr)
        return 3
    return 0


