"""`stewart run`: the calibration campaign on the real platform or on the embedded simulator.

    stewart run --poses POSES.csv [--geometry G] (--sim | --can-interface I --can-channel C --cmm PORT) -o RUN.mcap
    stewart run --resume RUN.mcap [...]          # continue an interrupted campaign

`run_session` is the library function behind it; `stewart demo` reuses it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from tqdm import tqdm

from calibration.errors import CalibrationError
from calibration.samples import read_poses_csv, write_poses_csv
from drivers import can_protocol as cp
from drivers.errors import DriverError
from hil import logformat as fmt
from hil.campaign import (
    CampaignConfig,
    CampaignError,
    CampaignResult,
    carry_over,
    register_cmm,
    resume_log,
    run_campaign,
)
from hil.controller import Controller, ControllerConfig, ControllerError
from hil.logwriter import LogWriter, software_version
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.session import Endpoints, SessionError, SimProcess, open_hardware
from hil.trajectory import check_target
from kinematics import (
    Geometry,
    GeometryError,
    LimitError,
    default_geometry_path,
    geometry_to_toml,
    load_geometry,
)
from kinematics.pose import Poses

logger = logging.getLogger(__name__)
DEFAULT_POSES = Path(__file__).resolve().parents[1] / "configs" / "poses-120.csv"


@dataclass
class RunReport:
    """What `run_session` did: the campaign result, the log path, loop statistics."""

    result: CampaignResult
    log_path: Path
    carried_over: int = 0
    loop: dict[str, Any] = field(default_factory=dict)


def poses_csv_text(poses: Poses, pose_ids: Sequence[int]) -> str:
    """The planned poses as CSV text (mm, degrees) with their pose_id column, for the log's metadata."""
    out = io.StringIO()
    out.write("x,y,z,roll,pitch,yaw,pose_id\n")
    for pose_id, pose in zip(pose_ids, poses, strict=True):
        shown = np.r_[pose[:3], np.degrees(pose[3:])]
        out.write(",".join(repr(float(v)) for v in shown) + f",{pose_id}\n")
    return out.getvalue()


def load_plan(path: str | Path) -> tuple[Poses, list[int]]:
    """Poses (mm, rad) and pose ids from a poses CSV (pose_id column optional: row numbers then)."""
    poses, extra = read_poses_csv(path)
    ids = extra.get("pose_id")
    pose_ids = list(range(len(poses)))
    for row, text in enumerate(ids or ()):
        try:
            pose_ids[row] = int(text)
        except ValueError:
            raise ValueError(f"{path}: data row {row + 1}: pose_id {text!r} is not a whole number. "
                             "Fix: give integer pose ids, or leave the column out") from None
    if len(set(pose_ids)) != len(pose_ids):
        raise ValueError(f"{path}: pose_id values repeat. Fix: give every pose its own id")
    return poses, pose_ids


def check_plan(path: str | Path, poses: Poses, geometry: Geometry) -> None:
    """ValueError naming the file and line of the first pose outside the workspace (wrong units, wrong rig)."""
    lines = [k + 1 for k, text in enumerate(Path(path).read_text(encoding="utf-8").splitlines())
             if text.strip() and not text.lstrip().startswith("#")][1:]  # data lines, after the header
    for row, pose in enumerate(poses):
        try:
            check_target(geometry, pose)
        except LimitError as error:
            line = lines[row] if row < len(lines) else row + 2
            raise ValueError(f"{path}, line {line}: pose {row + 1}: {error} (poses are mm and degrees; "
                             "metres or radians would do this)") from None


def plan_from_log(contents: fmt.LogContents, source: str) -> tuple[Poses, list[int]]:
    """The planned poses stored in an interrupted log's campaign metadata."""
    text = contents.metadata.get(fmt.META_CAMPAIGN, {}).get("poses_csv")
    if not text:
        raise ValueError(f"{source}: the log has no campaign plan (metadata '{fmt.META_CAMPAIGN}'). "
                         "Fix: give --poses with the same file as the interrupted run")
    table = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2)
    poses = table[:, :6].copy()
    poses[:, 3:] = np.radians(poses[:, 3:])
    return poses, [int(v) for v in table[:, 6]]


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event, on_stop: Callable[[str], None]) -> Iterator[None]:
    """SIGINT/SIGTERM set `stop` and call `on_stop` (in a thread) instead of killing the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        stop.set()
        threading.Thread(target=on_stop, args=(f"{name} received",), name="stewart-signal-stop").start()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_session(endpoints: Endpoints, geometry: Geometry, poses: Poses, pose_ids: Sequence[int], output: Path,
                resume: Path | None = None, campaign: CampaignConfig | None = None,
                controller_config: ControllerConfig | None = None, progress: bool = True,
                geometry_source: str = "", on_sample: Callable[[int, str], None] | None = None) -> RunReport:
    """Run (or resume) a campaign over `poses` and log it to `output`; returns what was done."""
    campaign = campaign or CampaignConfig()
    controller_config = controller_config or ControllerConfig()
    carried: set[int] = set()
    previous: fmt.LogContents | None = None
    if resume is not None:
        previous, aside = resume_log(resume)
        logger.info("interrupted log moved to %s", aside)
    metadata = {
        fmt.META_SOFTWARE: {"name": "stewart-hil", "version": software_version(), "format": fmt.FORMAT_VERSION},
        fmt.META_GEOMETRY: {"toml": geometry_to_toml(geometry), "path": geometry_source},
        fmt.META_CONFIG: {"rate_hz": str(controller_config.rate_hz), "min_average_cycles": str(campaign.min_average_cycles),
                          "ball_sigma_mm": str(campaign.ball_sigma_mm), "can_interface": endpoints.can_interface,
                          "can_channel": endpoints.can_channel, "cmm_port": endpoints.cmm_port},
        fmt.META_CAMPAIGN: {"poses_csv": poses_csv_text(poses, pose_ids), "count": str(len(poses))},
    }
    stop = threading.Event()
    with LogWriter(output, metadata=metadata) as log:
        if previous is not None:
            carried = carry_over(previous, log)
        todo = [i for i, pid in enumerate(pose_ids) if pid not in carried]
        with open_hardware(endpoints, campaign.cmm_timeout_s) as (_bus, legs, cmm):
            controller = Controller(legs, geometry, log, controller_config)
            bar = tqdm(total=len(pose_ids), initial=len(pose_ids) - len(todo), desc="campaign", unit="pose",
                       disable=not progress, file=sys.stderr, dynamic_ncols=True)
            with controller, bar, stop_on_signals(stop, lambda why: controller.stop(why, fault=False)):
                controller.enable()
                registration = register_cmm(cmm, geometry, campaign, log)

                def step(done: int, text: str) -> None:
                    bar.update(1)
                    bar.set_postfix_str(text[-40:])
                    if on_sample is not None:
                        on_sample(done, text)

                result = run_campaign(controller, cmm, registration, poses[todo], [pose_ids[i] for i in todo], log,
                                      campaign, step, stop)
                if stop.is_set() and not result.interrupted:
                    result.interrupted = "stopped by signal"
                loop = {"cycles": controller.stats.cycles, "overruns": controller.stats.overruns,
                        "stale_cycles": controller.stats.stale_cycles, "state": controller.state.value,
                        "fault": controller.fault_reason}
                controller.stop("campaign over", fault=False)  # no-op unless it is still under control
                controller.wait_stopped(2.0)
                controller.disable()
            log.event(f"campaign {'interrupted: ' + result.interrupted if result.interrupted else 'complete'}: "
                      f"{len(result.taken) + len(carried)} samples, {len(result.skipped)} skipped")
    return RunReport(result, output, len(carried), loop)


def build_parser() -> argparse.ArgumentParser:
    """Parser of `stewart run`."""
    parser = argparse.ArgumentParser(prog="stewart run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", help=argparse.SUPPRESS)
    parser.add_argument("--poses", help="poses CSV: x,y,z,roll,pitch,yaw (mm, degrees) [,pose_id]; default: the "
                                         "shipped 120 coordinate-exchange poses (configs/poses-120.csv)")
    parser.add_argument("--geometry", default=str(default_geometry_path()),
                        help="geometry TOML used for FK and IK (a calibrated one from 'stewart calibrate' works)")
    parser.add_argument("-o", "--output", help="the MCAP log to write (default: the --resume file)")
    parser.add_argument("--resume", help="continue the interrupted campaign of this log (it is kept aside)")
    target = parser.add_argument_group("platform (one of)")
    target.add_argument("--sim", action="store_true", help="the embedded simulator in its own process (slcan-pty)")
    target.add_argument("--sim-seed", type=int, default=0, help="seed of the simulator's true geometry")
    target.add_argument("--sim-truth", help="with --sim: write the simulator's true geometry here (evaluation only)")
    target.add_argument("--can-interface", help="python-can interface (slcan, socketcan, pcan, kvaser, ...)")
    target.add_argument("--can-channel", help="python-can channel (/dev/ttyACM0, can0, ...)")
    target.add_argument("--can-bitrate", type=int, default=cp.BITRATE, help="CAN bit rate (default 1000000)")
    target.add_argument("--cmm", help="CMM port or pyserial URL (/dev/ttyUSB0, socket://host:port, spy://...)")
    parser.add_argument("--rate", type=float, default=500.0, help="loop rate in Hz (default 500, up to 1000)")
    parser.add_argument("--ball-sigma", type=float, default=CampaignConfig.ball_sigma_mm,
                        help="CMM 1-sigma per coordinate in mm, for the pose covariances (default 0.005)")
    parser.add_argument("--realtime", type=int, default=DEFAULT_PRIORITY, metavar="PRIO",
                        help=f"SCHED_FIFO priority of the controller (and of --sim) (default {DEFAULT_PRIORITY}; "
                             "0 = normal scheduling)")
    limits = parser.add_argument_group("fault thresholds")
    limits.add_argument("--stale-cycles", type=int, default=ControllerConfig.stale_cycles,
                        help=f"stop after this many cycles without fresh readings (default {ControllerConfig.stale_cycles})")
    limits.add_argument("--overrun-limit", type=int, default=ControllerConfig.overrun_limit,
                        help=f"stop after this many overruns in a row (default {ControllerConfig.overrun_limit})")
    limits.add_argument("--tracking-error", type=float, default=ControllerConfig.tracking_error_mm,
                        help=f"stop when a leg lags its set-point by more, mm (default {ControllerConfig.tracking_error_mm:g})")
    parser.add_argument("--fault-resets", type=int, default=0,
                        help="faults the campaign may reset by itself, retrying the pose (default 0: a fault "
                             "stops the campaign; use --resume after fixing the cause)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `stewart run ...`; 0 when the campaign completed, 1 on errors, 3 when it was interrupted."""
    parser = build_parser()
    args = parser.parse_args(argv)
    output = args.output or args.resume
    if not output:
        parser.error("give -o RUN.mcap (or --resume RUN.mcap)")
    if not args.sim and not (args.can_interface and args.can_channel and args.cmm):
        parser.error("give --sim, or all of --can-interface, --can-channel and --cmm")
    if not 1.0 <= args.rate <= 1000.0:
        parser.error("--rate must be within 1..1000 Hz")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        geometry = load_geometry(args.geometry)
        resume = Path(args.resume) if args.resume else None
        if args.poses:
            poses, pose_ids = load_plan(args.poses)
            check_plan(args.poses, poses, geometry)  # before anything starts: all of it or nothing
        elif resume is not None:
            poses, pose_ids = plan_from_log(fmt.read_log(resume, [fmt.TOPIC_SAMPLES]), str(resume))
        else:
            poses, pose_ids = load_plan(DEFAULT_POSES)
        scheduling = enable_realtime(args.realtime)
        with contextlib.ExitStack() as stack:
            if args.sim:
                endpoints = stack.enter_context(SimProcess(seed=args.sim_seed, truth=args.sim_truth,
                                                           geometry=args.geometry,
                                                           extra_args=("--realtime", str(args.realtime))))
            else:
                endpoints = Endpoints(args.can_interface, args.can_channel, args.can_bitrate, args.cmm)
            start = time.monotonic()
            report = run_session(endpoints, geometry, poses, pose_ids, Path(output), resume,
                                 CampaignConfig(ball_sigma_mm=args.ball_sigma, fault_resets=args.fault_resets), ControllerConfig(rate_hz=args.rate, stale_cycles=args.stale_cycles,
                                                  overrun_limit=args.overrun_limit,
                                                  tracking_error_mm=args.tracking_error),
                                 progress=not args.no_progress, geometry_source=args.geometry)
    except (GeometryError, ValueError, SessionError, CampaignError, ControllerError, CalibrationError,
            fmt.LogFormatError, OSError, can.CanError, DriverError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    result = report.result
    print(f"scheduling: {scheduling}")
    print(f"{output}: {len(result.taken) + report.carried_over} samples "
          f"({report.carried_over} carried over), {len(result.skipped)} skipped, "
          f"{time.monotonic() - start:.1f} s")
    for pose_id, why in result.skipped.items():
        print(f"  pose {pose_id} skipped: {why}")
    if result.interrupted:
        print(f"interrupted: {result.interrupted}; continue with: stewart run --resume {output} ...", file=sys.stderr)
        return 3
    return 0


def write_default_poses(path: Path, poses: Poses) -> None:
    """Write a pose plan with pose ids 0..N-1 (used to make configs/poses-120.csv)."""
    write_poses_csv(path, poses, {"pose_id": [str(i) for i in range(len(poses))]})
