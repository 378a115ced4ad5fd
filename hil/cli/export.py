"""`stewart export RUN.mcap [--csv SAMPLES.csv] [--can FRAMES.blf] [--scene RIG.png [--at S]]`: what a log holds.

--csv writes the calibration samples; --can writes every CAN frame of /can/rx and /can/tx through python-can's
writers, in the format of the suffix (.blf, .asc, .log for candump, .csv, .trc, .mf4 with asammdf); --scene
draws the rig's 3D scene (/scene) at --at seconds into the log as a PNG, for those without Foxglove.
"""

from __future__ import annotations

import argparse
from typing import Any

from calibration import write_samples_csv
from calibration.errors import CalibrationError
from hil.cli.options import add_force
from hil.cli.outputs import OutputPlan
from hil.log import CAN_SUFFIXES, frames_from_log, write_can_log
from hil.log import format as fmt
from hil.view import plot_scene


def add_subparser(subparsers: Any) -> None:
    """Register `export`."""
    parser = subparsers.add_parser("export", help="write the samples of a log as CSV, its CAN frames as a CAN log",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", help="an MCAP log written by 'stewart run' (a truncated one is read up to the damage)")
    parser.add_argument("--csv", help="the samples CSV to write (s1..s6, x..yaw, covariance, balls, pose_id; mm and "
                                      "degrees)")
    parser.add_argument("--can", metavar="FRAMES", help=f"the CAN log to write ({', '.join(CAN_SUFFIXES)})")
    parser.add_argument("--scene", metavar="RIG.png", help="draw the rig's 3D scene as a PNG")
    parser.add_argument("--at", type=float, default=None, metavar="S",
                        help="with --scene: seconds into the log (default: the middle of it)")
    add_force(parser)
    parser.set_defaults(run=run_export, error=parser.error)


def run_export(args: argparse.Namespace) -> int:
    """Write the samples and/or the CAN frames of the log; 1 when the log holds none."""
    if not (args.csv or args.can or args.scene):
        args.error("give one or more of --csv SAMPLES.csv, --can FRAMES.blf, --scene RIG.png")
    OutputPlan().read(args.log).write(args.csv, "samples CSV").write(args.can, "CAN log") \
        .write(args.scene, "scene picture").check(args.force)
    topics = [t for t, wanted in ((fmt.TOPIC_SAMPLES, args.csv), (fmt.TOPIC_CAN_RX, args.can),
                                  (fmt.TOPIC_CAN_TX, args.can), (fmt.TOPIC_SCENE, args.scene)) if wanted]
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
            raise fmt.LogFormatError(f"{args.log}: the log holds no CAN frames. Fix: give a log written by 'stewart run'")
        count = write_can_log(args.can, frames)
        print(f"{args.can}: {count} CAN frames from {args.log}{note}")
    if args.scene:
        scenes = contents.topic(fmt.TOPIC_SCENE)
        if not scenes:
            raise fmt.LogFormatError(f"{args.log}: the log holds no /scene. Fix: record with 'stewart run' "
                                 "(--scene-rate above 0)")
        start = scenes[0].log_time_ns
        at_ns = (scenes[-1].log_time_ns - start) // 2 if args.at is None else int(args.at * 1e9)
        chosen = min(scenes, key=lambda m: abs(m.log_time_ns - start - at_ns))
        seconds = (chosen.log_time_ns - start) / 1e9
        plot_scene(args.scene, chosen.payload, f"{args.log}: the rig at {seconds:.1f} s (/scene)")
        print(f"{args.scene}: the scene at {seconds:.1f} s of {args.log}{note}")
    return 0
