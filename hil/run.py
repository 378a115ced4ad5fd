"""A campaign session: the pose plan, its checks, and `run_session`, behind `stewart run` and `stewart demo`."""

from __future__ import annotations

import contextlib
import io
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

import configs
from calibration import read_poses_csv, write_poses_csv
from configs import shipped_path
from drivers.canopen import DEFAULT_BUDGET_PCT, LegNetwork
from drivers.canopen.cia408 import DeviceState
from drivers.errors import DriverError
from hil.bus_load import BusLoadMeter, checked_loads
from hil.campaign import (
    CampaignConfig,
    CampaignResult,
    carry_over,
    register_cmm,
    resume_log,
    run_campaign,
)
from hil.log import ProcessLogWriter, software_version
from hil.log import format as fmt
from hil.loop import Controller, ControllerConfig, check_target
from hil.session import Endpoints, open_hardware
from hil.view import SCENE_RATE_HZ, LiveView, LogFanout, ScenePublisher
from kinematics import (
    Geometry,
    LimitError,
    Poses,
    geometry_to_toml,
)

logger = logging.getLogger(__name__)
DEFAULT_POSES = shipped_path(configs.DEFAULT_POSES)


@dataclass
class RunReport:
    """What `run_session` did: the campaign result, the log path, loop statistics."""

    result: CampaignResult
    log_path: Path
    carried_over: int = 0
    loop: dict[str, Any] = field(default_factory=dict)
    bus_load: str = ""  # each bus's computed and measured load, one line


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

    fired: list[int] = []

    def handler(signum: int, _frame: object) -> None:
        if fired:  # a repeat, or a second signal inside this handler: the stop is under way (and `stop.set()`
            return  # takes a lock that the interrupted handler may hold: a deadlock, seen in the sim's)
        fired.append(signum)
        stop.set()
        threading.Thread(target=on_stop, args=(f"{signal.Signals(signum).name} received",),
                         name="stewart-signal-stop").start()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_session(endpoints: Endpoints, geometry: Geometry, poses: Poses, pose_ids: Sequence[int], output: Path,
                resume: Path | None = None, campaign: CampaignConfig | None = None,
                controller_config: ControllerConfig | None = None, progress: bool = True,
                geometry_source: str = "", on_sample: Callable[[int, str], None] | None = None,
                live: LiveView | None = None, scene_hz: float = SCENE_RATE_HZ, time_scale: float = 1.0,
                end_drives: str = "hold", bus_budget_pct: float = DEFAULT_BUDGET_PCT) -> RunReport:
    """Run (or resume) a campaign over `poses` and log it to `output` (and to `live` viewers); returns what was
    done. `scene_hz` 0 logs no /scene; `time_scale`: start-up waits and the drives' watchdog that many times
    longer (the configurations carry their own, ControllerConfig.slowed and CampaignConfig.slowed); `end_drives`:
    "hold" leaves the drives in HOLD at the end, "disabled" in DISABLED; a rate that loads a bus over
    `bus_budget_pct` (%) is refused with BusBudgetError before anything opens."""
    campaign = campaign or CampaignConfig()
    controller_config = controller_config or ControllerConfig()
    rig, loads = checked_loads(endpoints.rig, controller_config.rate_hz, bus_budget_pct, endpoints.can_bitrate,
                               channels=len(endpoints.can_channel.split(",")))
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
    with ProcessLogWriter(output, metadata=metadata, time_scale=time_scale) as writer:  # off this process's lock
        log = LogFanout(writer, live)
        if previous is not None:
            carried = carry_over(previous, writer)
        todo = [i for i, pid in enumerate(pose_ids) if pid not in carried]
        strokes = [(float(lo), float(hi)) for lo, hi in geometry.stroke]
        meter = BusLoadMeter(loads, rig, log)
        with open_hardware(endpoints, campaign.cmm_timeout_s, time_scale, strokes) as (_bus, legs, cmm), meter:
            meter.attach(legs)  # after the start-up's SDO exchange: the steady state
            controller = Controller(legs, geometry, log, controller_config)
            bar = tqdm(total=len(pose_ids), initial=len(pose_ids) - len(todo), desc="campaign", unit="pose",
                       disable=not progress, file=sys.stderr, dynamic_ncols=True)
            scene = ScenePublisher(log, geometry, controller, legs.drive_states, scene_hz) if scene_hz > 0 else None
            with controller, bar, stop_on_signals(stop, lambda why: controller.stop(why, fault=False)), \
                    scene or contextlib.nullcontext():
                registration = register_cmm(cmm, geometry, campaign, log)  # before the loop takes the drives
                controller.enable(2.0 * time_scale)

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
                        "fault": controller.fault_reason, "stalls": controller.stalls,
                        "longest_stall_ms": controller.stats.longest_stall_ns / 1e6,
                        "poses_repeated": result.repeated}
                controller.stop("campaign over", fault=False)  # no-op unless it is still under control
                controller.wait_stopped(2.0 * time_scale)
                if end_drives == "disabled":
                    controller.disable()
                _drives_reported(legs, end_drives, 1.0 * time_scale)
            log.event(f"campaign {'interrupted: ' + result.interrupted if result.interrupted else 'complete'}: "
                      f"{len(result.taken) + len(carried)} samples, {len(result.skipped)} skipped")
            bus_load = meter.summary()
    return RunReport(result, output, len(carried), loop, bus_load)


def _drives_reported(legs: LegNetwork, end_drives: str, timeout_s: float) -> None:
    """Wait (the loop still SYNCs, in IDLE) until the drives' status TPDOs report the end state, so that the log
    ends with it; a drive that does not is logged, the campaign's result stands."""
    state = DeviceState.DISABLED if end_drives == "disabled" else DeviceState.HOLD
    try:
        legs.wait_drive_state(state, timeout_s)
    except DriverError as error:
        logger.warning("at the end of the campaign: %s", error)


def write_default_poses(path: Path, poses: Poses) -> None:
    """Write a pose plan with pose ids 0..N-1 (used to make configs/poses-120.csv)."""
    write_poses_csv(path, poses, {"pose_id": [str(i) for i in range(len(poses))]})
