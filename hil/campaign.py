"""The calibration campaign: register the CMM, then move, settle, average, measure and record at every pose.

`run_campaign` drives a running `Controller` and a CMM (`drivers.cmm.AnyCMM`: the serial CMM reports centres; the
I++ CMM is aimed at the balls predicted from `--cmm-frame`, then from the registration and the commanded pose,
and probes and fits them itself); every sample goes to the MCAP log as a
`stewart.CalibrationSample` (see hil.log.format) the moment it is taken, so a killed run keeps it. A failed CMM
measurement is retried, then the pose is skipped with the reason logged; an unreachable pose is refused and
skipped. A host stall of the loop during a pose's settle or measurement does not end the campaign: the
controller rides it through, and the pose is settled and measured again (a sample is only taken after a
settle window with no stall in it). `resume_log` prepares `--resume`: it keeps the samples already taken and
says which poses are left.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calibration import FrameFit, cmm_to_base, fit_pose
from calibration.errors import CalibrationError
from drivers.cmm import AnyCMM, CMMMeasurement
from drivers.errors import CMMError, DriverError
from hil.log import QueuedLog
from hil.log import format as fmt
from hil.loop import Controller, ControllerError, Logger, State
from kinematics import Geometry, LimitError, Pose, Poses, pose_to_display, transform_points

Progress = Callable[[int, str], None]  # (poses done so far, status text)


SAMPLE_WAIT_S = 5.0  # a sample may wait this long for room in the log queue: samples are never dropped silently


class CampaignError(Exception):
    """The campaign cannot start or go on (no CMM registration, controller fault); says what to do."""


@dataclass(frozen=True)
class CampaignConfig:
    """Sampling settings: fewest readings averaged per pose, settle timeout (s), CMM tries, ball sigma (mm)."""

    min_average_cycles: int = 10  # readings averaged while the CMM measures: at least this many cycles
    settle_timeout_s: float = 15.0
    cmm_tries: int = 3
    cmm_timeout_s: float = 5.0  # one measurement, trigger to end line
    ball_sigma_mm: float = 0.005  # the CMM's 1-sigma per coordinate, for the pose covariances
    registration_measurements: int = 3
    reset_pause_s: float = 0.5
    fault_resets: int = 0  # device faults the campaign may reset on its own, retrying the pose; 0 on a real rig
    max_pose_repeats: int = 10  # a pose whose measurement host stalls spoil more often than this is skipped
    # A probing (I++) CMM must be told where the balls are: a rough pose of the base frame in the CMM frame
    # (mm, rad), or rough CMM-frame centres of the base balls by id; from the registration on, it is predicted.
    cmm_frame_guess: tuple[float, ...] | None = None
    cmm_base_guess: tuple[tuple[str, tuple[float, float, float]], ...] = ()

    def slowed(self, factor: float) -> CampaignConfig:
        """The timeouts `factor` times longer, for a slow machine (ControllerConfig.slowed)."""
        return replace(self, settle_timeout_s=self.settle_timeout_s * factor,
                       cmm_timeout_s=self.cmm_timeout_s * factor, reset_pause_s=self.reset_pause_s * factor)


@dataclass
class CampaignResult:
    """What a campaign did: samples taken (pose ids), poses skipped with reasons, whether it was interrupted."""

    taken: list[int] = field(default_factory=list)
    skipped: dict[int, str] = field(default_factory=dict)
    interrupted: str = ""
    measured: dict[int, Pose] = field(default_factory=dict)  # pose id -> CMM-fitted pose (mm, rad)
    repeated: int = 0  # settle-and-measure rounds done again because a host stall fell into them


def ball_array(measured: dict[str, NDArray[np.float64]], prefix: str, count: int) -> tuple[NDArray[np.float64],
                                                                                           NDArray[np.bool_]]:
    """Balls `prefix`1..count as (count, 3) mm with a mask of which were measured."""
    points = np.full((count, 3), np.nan)
    found = np.zeros(count, dtype=bool)
    for k in range(count):
        point = measured.get(f"{prefix}{k + 1}")
        if point is not None:
            points[k] = point
            found[k] = True
    return points, found


def _ids(prefix: str, points: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    return {f"{prefix}{k + 1}": p for k, p in enumerate(points)}


def base_guess(geometry: Geometry, config: CampaignConfig) -> dict[str, NDArray[np.float64]]:
    """Rough CMM-frame centres of the base balls (mm), from --cmm-frame: for a probing CMM's first look."""
    if config.cmm_base_guess:
        return {k: np.array(v, dtype=np.float64) for k, v in config.cmm_base_guess}
    if config.cmm_frame_guess is None:
        raise CampaignError("an I++ CMM probes points, so it must know roughly where the base balls are. Fix: give "
                            "--cmm-frame x,y,z,roll,pitch,yaw (the base frame in the CMM frame, mm and degrees, "
                            "good to a few mm) or --cmm-frame BASE_BALLS.toml (their rough centres)")
    return _ids("B", transform_points(np.array(config.cmm_frame_guess), geometry.balls_base))


def _ball_sigma(measurement: CMMMeasurement, ids: list[str], config: CampaignConfig) -> float:
    """The 1-sigma per coordinate of these balls: the sphere fits' when the CMM probed them, else the config's."""
    sigma = measurement.centre_sigma_mm(ids)
    return config.ball_sigma_mm if sigma is None else sigma


def log_measurement(log: Logger | None, measurement: CMMMeasurement, pose_id: int,
                    registration: FrameFit | None = None) -> None:
    """/cmm/balls (centres, and the sphere fits of a probing CMM) and /cmm/points (its every PtMeas; with the
    `registration`, also in the base frame, for the scene)."""
    if log is None:
        return
    now = time.time_ns()
    balls: dict[str, object] = {"t_ns": time.monotonic_ns(), "pose_id": pose_id, "frame": "cmm",
                                "balls_mm": {k: v.tolist() for k, v in measurement.balls.items()}}
    if measurement.fits:
        balls["fits"] = {k: {"radius_mm": f.radius, "rms_mm": f.rms, "sigma_mm": f.sigma.tolist(), "points": f.points}
                         for k, f in measurement.fits.items()}
    log.log(fmt.TOPIC_CMM_BALLS, balls, now)
    if measurement.probes:
        points: list[dict[str, object]] = [
            {"ball": p.ball, "t_ns": p.t_ns, "nominal_mm": p.nominal.tolist(), "normal": p.normal.tolist(),
             "point_mm": None if p.point is None else p.point.tolist(), "tip_radius_mm": p.tip_radius_mm,
             "outcome": p.outcome} for p in measurement.probes]
        if registration is not None:
            for point, probe in zip(points, measurement.probes, strict=True):
                point["point_base_mm"] = (None if probe.point is None
                                          else cmm_to_base(registration, probe.point[None])[0].tolist())
        log.log(fmt.TOPIC_CMM_POINTS, {"t_ns": time.monotonic_ns(), "pose_id": pose_id, "frame": "cmm",
                                       "points": points}, now)


def register_cmm(cmm: AnyCMM, geometry: Geometry, config: CampaignConfig, log: Logger | None = None) -> FrameFit:
    """The base frame in the CMM frame, from the base tooling balls averaged over a few measurements.

    A probing (I++) CMM is aimed at the rough guess first (with a wide search), then at the balls predicted
    from that first registration."""
    count = len(geometry.balls_base)
    aim = getattr(cmm, "aim", None)
    if aim is not None:
        aim(base_guess(geometry, config), wide=True)
    samples = []
    sigmas = []
    for k in range(config.registration_measurements):
        try:
            measurement = cmm.measure()
        except CMMError as error:
            raise CampaignError(f"the CMM could not register its frame: {error}. Fix: check that the CMM is on, "
                                "connected and sees the base tooling balls") from error
        log_measurement(log, measurement, -1)
        points, found = ball_array(measurement.base_balls(), "B", count)
        if found.sum() < 3:
            raise CampaignError(f"the CMM saw only {int(found.sum())} of {count} base tooling balls; at least 3 are "
                                "needed to register the CMM frame. Fix: clear the line of sight to the base balls"
                                f"{' (and check --cmm-frame)' if aim is not None else ''}")
        samples.append(np.where(found[:, None], points, np.nan))
        sigmas.append(_ball_sigma(measurement, list(measurement.base_balls()), config))
        if aim is not None and k == 0:
            first = fit_pose(geometry.balls_base[found], points[found], sigmas[0])
            aim(_ids("B", transform_points(first.pose, geometry.balls_base)))
    mean = np.nanmean(np.array(samples), axis=0)
    seen = ~np.isnan(mean[:, 0])
    sigma = float(np.sqrt(np.mean(np.square(sigmas)))) / np.sqrt(config.registration_measurements)
    fit = fit_pose(geometry.balls_base[seen], mean[seen], sigma)
    if log is not None:
        log.event(f"CMM registered from {int(seen.sum())} base balls: base frame in CMM frame "
                  f"{pose_to_display(fit.pose).round(4).tolist()} (mm, deg), fit rms {fit.rms * 1e3:.1f} µm")
    return fit


def fit_platform(geometry: Geometry, measurement: CMMMeasurement, registration: FrameFit,
                 sigma_mm: float) -> tuple[FrameFit, NDArray[np.float64]]:
    """Platform pose in the base frame from the measured platform balls; also the balls in the base frame.
    `sigma_mm` is the balls' 1-sigma per coordinate, unless the CMM's sphere fits give their own."""
    count = len(geometry.balls_platform)
    points, found = ball_array(measurement.platform_balls(), "P", count)
    if found.sum() < 3:
        raise CMMError(f"only {int(found.sum())} of {count} platform balls measured; 3 or more are needed")
    in_base = np.full_like(points, np.nan)
    in_base[found] = cmm_to_base(registration, points[found])
    sigma = measurement.centre_sigma_mm(list(measurement.platform_balls()))
    return fit_pose(geometry.balls_platform[found], in_base[found], sigma_mm if sigma is None else sigma), in_base


def measure_pose(controller: Controller, cmm: AnyCMM, registration: FrameFit, config: CampaignConfig,
                 log: Logger | None, pose_id: int, target: Pose | None = None
                 ) -> tuple[FrameFit, NDArray[np.float64], CMMMeasurement]:
    """One CMM measurement of the platform, retried up to `cmm_tries`; logs balls and the fitted pose.
    A probing CMM is aimed at the platform balls predicted from the commanded `target` and the registration."""
    aim = getattr(cmm, "aim", None)
    if aim is not None and target is not None:
        aim(_ids("P", transform_points(registration.pose, transform_points(target, controller.geometry.balls_platform))))
    error: Exception | None = None
    for attempt in range(1, config.cmm_tries + 1):
        try:
            measurement = cmm.measure()
            log_measurement(log, measurement, pose_id, registration)
            fit, balls = fit_platform(controller.geometry, measurement, registration, config.ball_sigma_mm)
        except CMMError as exc:
            error = exc
            if log is not None:
                log.event(f"pose {pose_id}: CMM measurement {attempt} of {config.cmm_tries} failed: {exc}",
                          fmt.LOG_WARNING)
            continue
        if log is not None:
            now = time.time_ns()
            log.log(fmt.TOPIC_CMM_POSE, fmt.pose_in_frame(fit.pose, now), now)
        return fit, balls, measurement
    raise CMMError(f"pose {pose_id}: {config.cmm_tries} CMM measurements failed; last: {error}")


def run_campaign(controller: Controller, cmm: AnyCMM, registration: FrameFit, poses: Poses, pose_ids: Sequence[int],
                 log: Logger | None, config: CampaignConfig | None = None, progress: Progress | None = None,
                 stop: threading.Event | None = None) -> CampaignResult:
    """Visit every pose in order and record a calibration sample at each; the controller must be ENABLED."""
    config = config or CampaignConfig()
    result = CampaignResult()
    resets = 0
    for done, (pose_id, target) in enumerate(zip(pose_ids, poses, strict=True)):
        while True:
            if stop is not None and stop.is_set():
                result.interrupted = "stop requested"
                return result
            try:
                outcome = _visit(controller, cmm, registration, target, pose_id, log, config, result)
                break
            except ControllerError as exc:
                controller.wait_stopped(1.0)
                if (controller.state != State.FAULT or controller.host_fault or resets >= config.fault_resets
                        or (stop and stop.is_set())):  # the host's timing is no device fault to reset
                    result.interrupted = str(exc)
                    if log is not None:
                        log.event(f"campaign stopped at pose {pose_id}: {exc}", fmt.LOG_ERROR)
                    return result
                resets += 1
                if log is not None:
                    log.event(f"pose {pose_id}: fault reset {resets} of {config.fault_resets} after: "
                              f"{controller.fault_reason}; retrying the pose", fmt.LOG_WARNING)
                time.sleep(config.reset_pause_s)  # let a stalled device recover before re-enabling
                try:
                    controller.reset_fault()
                    controller.enable()
                except (ControllerError, DriverError) as again:
                    result.interrupted = f"{exc}; the reset failed: {again}"
                    return result
        if isinstance(outcome, str):
            result.skipped[pose_id] = outcome
            if log is not None:
                log.event(f"pose {pose_id} skipped: {outcome}", fmt.LOG_WARNING)
            if not getattr(cmm, "available", True):  # a silent CMM would cost every remaining pose its tries
                result.interrupted = f"the CMM is unavailable: {cmm.unavailable_reason}"
                if log is not None:
                    log.event(f"campaign stopped at pose {pose_id}: {result.interrupted}", fmt.LOG_ERROR)
                return result
            continue
        fit, mean, balls = outcome
        result.taken.append(pose_id)
        result.measured[pose_id] = fit.pose
        if log is not None and not log.log(
                fmt.TOPIC_SAMPLES, fmt.sample_message(pose_id, mean, fit.pose, fit.covariance, fit.rms, target, balls,
                                                      time.monotonic_ns()), wait_s=SAMPLE_WAIT_S):
            result.taken.pop()
            result.measured.pop(pose_id)
            result.interrupted = (f"the log writer could not take the sample of pose {pose_id} "
                                  f"({log.error!r}); check the disk, then --resume")
            return result
        if progress is not None:
            progress(done + 1, f"pose {pose_id}: fit rms {fit.rms * 1e3:.1f} µm")
    return result


def _visit(controller: Controller, cmm: AnyCMM, registration: FrameFit, target: Pose, pose_id: int,
           log: Logger | None, config: CampaignConfig, result: CampaignResult
           ) -> tuple[FrameFit, NDArray[np.float64], NDArray[np.float64]] | str:
    """Move, settle, measure one pose: (fit, mean readings, balls), or the reason it was skipped.

    Settle and measurement are done again when a host stall fell into them (`controller.stalls` changed).
    """
    try:
        controller.move_to(target)
    except LimitError as exc:
        return str(exc)
    for _ in range(config.max_pose_repeats + 1):
        stalls = controller.wait_settled(config.settle_timeout_s)  # a settle window after the last stall
        controller.begin_average()  # the readings are averaged over the CMM's own measuring time
        try:
            fit, balls, _ = measure_pose(controller, cmm, registration, config, log, pose_id, target)
        except (CMMError, CalibrationError) as exc:  # no or unusable balls: the pose is skipped
            controller.end_average(0)
            return str(exc)
        controller.wait_average(config.min_average_cycles)  # a CMM quicker than that: the pose is still held
        mean, _, count = controller.end_average(0)
        if controller.stalls == stalls:
            if count < config.min_average_cycles:
                raise ControllerError(f"only {count} fresh readings while sampling, {config.min_average_cycles} "
                                      "needed, and no host stall to explain it; check the encoders")
            return fit, mean, balls
        result.repeated += 1  # a stall took the readings (or the settle) away: measure again
        if log is not None:
            log.event(f"pose {pose_id}: a host stall fell into its settle or measurement; settling and "
                      "measuring it again", fmt.LOG_WARNING)
    return (f"host stalls spoiled {config.max_pose_repeats + 1} measurements in a row; lower --rate or the "
            "machine's load")


def order_for_travel(poses: Poses, start: Pose, speeds: NDArray[np.float64]) -> NDArray[np.int64]:
    """A visiting order (greedy nearest neighbour in move time, |Δ|/speed per axis) that shortens the tour."""
    left = list(range(len(poses)))
    order = []
    here = np.asarray(start, dtype=np.float64)
    while left:
        times = np.max(np.abs(poses[left] - here) / speeds, axis=1)
        k = left.pop(int(np.argmin(times)))
        order.append(k)
        here = poses[k]
    return np.array(order, dtype=np.int64)


def resume_log(path: str | os.PathLike[str]) -> tuple[fmt.LogContents, Path]:
    """Read an interrupted log and move it aside (RUN.interrupted-K.mcap); returns its contents and new path."""
    source = Path(path)
    contents = fmt.read_log(source, [fmt.TOPIC_SAMPLES])  # and the metadata; the cyclic topics are not decoded
    k = 1
    while (aside := source.with_name(f"{source.stem}.interrupted-{k}{source.suffix}")).exists():
        k += 1
    os.replace(source, aside)
    return contents, aside


def carry_over(contents: fmt.LogContents, log: QueuedLog) -> set[int]:
    """Copy the samples of an interrupted log into the new one; returns their pose ids."""
    done: set[int] = set()
    for message in contents.topic(fmt.TOPIC_SAMPLES):
        pose_id = int(message.payload.get("pose_id", -1))
        if pose_id in done or pose_id < 0:
            continue
        done.add(pose_id)
        log.log(fmt.TOPIC_SAMPLES, message.payload, message.log_time_ns)
    log.event(f"resumed: {len(done)} samples carried over from the interrupted log")
    return done
