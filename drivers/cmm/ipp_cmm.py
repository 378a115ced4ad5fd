"""A CMM that speaks I++ DME: it probes points on each tooling ball, fits the spheres and reports the centres.

`IppCMM("ipp://HOST:PORT", IppSettings(...))` connects and runs the session exchange: StartSession,
ClearAllErrors, IsHomed (Home only with `settings.home`), EnumTools and ChangeTool (`settings.tool`, else the
first tool that is not NoTool/RefTool), SetCoordSystem(MachineCsy), OnPtMeasReport(X(), Y(), Z(), IJK(), ER()),
and the probing distances (SetProp Tool.PtMeasPar.Approach/Search/Retract).

It measures where it is aimed: `aim({ball id: nominal centre})` (CMM frame, mm; `wide=True` for a first,
rough guess) and then `measure()`, as the campaign calls the serial CMM, or `measure_balls(targets)` at once.
Each ball gets `settings.points` PtMeas (the pole facing `settings.approach`, the others around it), each along
the sphere's normal, with a GoTo to a clearance point above the ball before each. Between balls the probe goes
straight up (along `settings.approach`) to a travel height above every ball of the measurement, across, and
down to the next ball's clearance point; the first move of a session goes from wherever the probe is. The reported point is taken
to be the tip centre (ER() is the tip radius), so the fitted radius must be ball + tip radius.

Errors: severity 0-1 retries the point; severity 2 gets ClearAllErrors and one retry of the point; a point that
fails twice, or a ball whose fit stays poor after one more probing, is reported missing. Severity 3 and 9
stop: CMMServerError, and `available` stays False (the machine needs its user). A dropped connection or a
timeout makes `available` False too; the next `measure()` reconnects once and starts a new session.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from drivers.cmm import ipp_protocol as proto
from drivers.cmm.ipp_client import IppSession
from drivers.cmm.measurement import CMMMeasurement, Point, ProbeRecord
from drivers.cmm.sphere_fit import SphereFit, probe_plan
from drivers.cmm.sphere_fit import fit_sphere as _fit
from drivers.errors import CMMError, CMMProtocolError, CMMServerError

logger = logging.getLogger(__name__)
NOT_A_PROBE = ("NoTool", "RefTool")


@dataclass(frozen=True)
class IppSettings:
    """How to measure: tool, homing, ball radius and probing (mm), fit limits, timeouts (s)."""

    tool: str | None = None  # None: the first tool EnumTools lists that is not NoTool/RefTool
    home: bool = False  # Home() when IsHomed says 0; otherwise that is an error for the user
    ball_radius_mm: float = 10.0
    points: int = 5
    polar_deg: float = 90.0  # the points around the pole: on the equator (the pole then fixes the height well)
    approach_mm: float = 10.0  # PtMeas starts this far off the nominal surface...
    search_mm: float = 10.0  # ... and searches this far past it
    wide_factor: float = 2.0  # approach and search this many times longer for a rough first guess
    retract_mm: float = 2.0
    clearance_mm: float = 5.0  # the GoTo point above a ball: ball radius + approach + this
    approach: tuple[float, float, float] = (0.0, 0.0, 1.0)  # the side the probe comes from (CMM frame)
    max_rms_mm: float = 0.010  # a fit with larger radial rms is poor
    radius_tolerance_mm: float = 0.050  # |fitted radius - (ball + tip radius)| above this is poor
    point_sigma_mm: float = 0.001  # a priori probing noise, the floor of each centre's sigma
    timeout_s: float = 10.0  # one transaction (a PtMeas with its move)
    home_timeout_s: float = 120.0


@dataclass(frozen=True)
class BallTarget:
    """Where a ball is expected: nominal centre (3,) mm in the CMM frame, and its radius mm."""

    centre: tuple[float, float, float]
    radius_mm: float


class IppCMM:
    """An I++ DME CMM behind the campaign's CMM interface; see the module docstring."""

    def __init__(self, url: str, settings: IppSettings | None = None) -> None:
        self.url = url
        self.settings = settings or IppSettings()
        if self.settings.points < 4:
            raise ValueError(f"{self.settings.points} points per ball cannot fix a sphere. Fix: probe 4 or more")
        self.available = True
        self.unavailable_reason = ""
        self.needs_user = ""  # a severity >= 3 error: no reconnect, the machine needs its user
        self.tool = ""
        self.tools: list[str] = []
        self.tip_radius_mm = math.nan
        self.reconnects = 0
        self._targets: dict[str, BallTarget] = {}
        self._wide = False
        self._params: dict[str, float] = {}
        self._last: Point | None = None  # where the last GoTo left the tip (None: not known)
        self._seq = 0
        self.session = self._connect()

    # --- session ---------------------------------------------------------------------------------------------

    def _connect(self) -> IppSession:
        session = IppSession.open_url(self.url, self.settings.timeout_s)
        self.session = session
        self._params = {}
        self._last = None
        try:
            self._start()
        except BaseException:
            session.close()
            raise
        return session

    def _start(self) -> None:
        call = self.session.call
        call("StartSession()")
        call("ClearAllErrors()")
        if not self._is_homed():
            if not self.settings.home:
                raise CMMError(f"the CMM at {self.session.where} is not homed. Fix: home it at its console, or "
                               "give --cmm-home to let stewart home it (the machine then moves on its own)")
            call("Home()", self.settings.home_timeout_s)
        self.tools = [_text(body, "EnumTools") for body in call("EnumTools()")]
        candidates = [t for t in self.tools if t not in NOT_A_PROBE]
        tool = self.settings.tool or (candidates[0] if candidates else "")
        if tool not in self.tools:
            raise CMMError(f"tool {tool!r} is not among the CMM's tools ({', '.join(self.tools) or 'none'}). "
                           "Fix: give --cmm-tool with one of them")
        call(proto.method("ChangeTool", [proto.quote(tool)]), self.settings.home_timeout_s)
        self.tool = tool
        call("SetCoordSystem(MachineCsy)")
        call("OnPtMeasReport(X(), Y(), Z(), IJK(), ER())")

    def _is_homed(self) -> bool:
        bodies = self.session.call("IsHomed()")
        try:
            items = proto.parse_items(bodies[0]) if len(bodies) == 1 else []
        except proto.IppLineError as exc:
            raise self._protocol(f"IsHomed() answered a malformed body: {exc}") from None
        call = items[0] if len(items) == 1 else None
        if not (isinstance(call, proto.Call) and call.name == "IsHomed" and call.args and len(call.args) == 1
                and isinstance(call.args[0], proto.Number) and call.args[0].text in ("0", "1")):
            raise self._protocol(f"IsHomed() answered {bodies!r}, not one # IsHomed(0|1)")
        return call.args[0].text == "1"

    def _set_params(self, wide: bool) -> None:
        s = self.settings
        factor = s.wide_factor if wide else 1.0
        for name, value in (("Approach", s.approach_mm * factor), ("Search", s.search_mm * factor),
                            ("Retract", s.retract_mm)):
            if self._params.get(name) != value:
                self.session.call(proto.set_prop(f"Tool.PtMeasPar.{name}", value))
                self._params[name] = value

    def _protocol(self, message: str) -> CMMProtocolError:
        error = CMMProtocolError(f"{message} (I++ server at {self.session.where})")
        self.session.broken = self.session.broken or str(error)
        return error

    def _unavailable(self, error: CMMError) -> CMMError:
        self.available = False
        self.unavailable_reason = str(error)
        return error

    def close(self) -> None:
        """End the session (EndSession on every path) and close the connection."""
        self.session.close()

    def __enter__(self) -> IppCMM:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- measuring -------------------------------------------------------------------------------------------

    def aim(self, centres: Mapping[str, ArrayLike], wide: bool = False) -> None:
        """Measure these balls next: nominal centres (3,) mm CMM frame; `wide` for a rough first guess."""
        self._targets = {k: BallTarget(_xyz(v), self.settings.ball_radius_mm) for k, v in centres.items()}
        self._wide = wide

    def measure(self, timeout_s: float | None = None) -> CMMMeasurement:
        """Measure the balls last aimed at (the campaign's CMM interface); `timeout_s` is per transaction."""
        if not self._targets:
            raise CMMError("the I++ CMM was not told where the balls are. Fix: aim() it (the campaign does this "
                           "from --cmm-frame and the registration)")
        return self.measure_balls(self._targets, self._wide)

    def measure_balls(self, targets: Mapping[str, BallTarget], wide: bool = False,
                      on_ball: Callable[[str], None] | None = None) -> CMMMeasurement:
        """Probe and fit every ball of `targets` (CMM frame, mm); missing balls are listed, not raised.
        `on_ball(id)` is called after each ball (a progress bar)."""
        if self.needs_user:
            raise CMMError(self.needs_user)
        if self.session.broken:
            self._reconnect()
        started = time.monotonic_ns()
        self._seq += 1
        balls: dict[str, Point] = {}
        status: dict[str, str] = {}
        fits: dict[str, SphereFit] = {}
        probes: list[ProbeRecord] = []
        reasons: dict[str, str] = {}
        try:
            self._set_params(wide)
            travel = max(float(np.dot(self._clear(t, wide), self._up)) for t in targets.values())
            for ball_id, target in targets.items():
                self._travel_to(self._clear(target, wide), travel)
                fit, why = self._measure_ball(ball_id, target, wide, probes)
                if fit is None:
                    status[ball_id] = "NOTFOUND"
                    reasons[ball_id] = why
                    logger.warning("I++ CMM: ball %s missing: %s", ball_id, why)
                else:
                    balls[ball_id], fits[ball_id], status[ball_id] = fit.centre, fit, "OK"
                if on_ball is not None:
                    on_ball(ball_id)
        except CMMServerError as error:
            if error.severity >= 3:
                self.needs_user = str(error)
            raise self._unavailable(error) from None
        except CMMError as error:
            raise self._unavailable(error) from None
        self.available, self.unavailable_reason = True, ""
        missing = tuple(k for k, v in status.items() if v == "NOTFOUND")
        extra = {f"missing.{k}": v for k, v in reasons.items()}
        return CMMMeasurement(self._seq, balls, status, missing, started, time.monotonic_ns(), 0, extra, fits,
                              tuple(probes))

    def _reconnect(self) -> None:
        logger.warning("I++ CMM: reconnecting after: %s", self.session.broken)
        self.session.close()
        self.reconnects += 1
        try:
            self._connect()
        except CMMError as error:
            raise self._unavailable(error) from None

    @property
    def _up(self) -> Point:
        return np.asarray(self.settings.approach, dtype=np.float64) / np.linalg.norm(self.settings.approach)

    def _clear(self, target: BallTarget, wide: bool) -> Point:
        """The point above a ball from which it is probed (mm, CMM frame)."""
        s = self.settings
        reach = target.radius_mm + s.approach_mm * (s.wide_factor if wide else 1.0) + s.clearance_mm
        return np.asarray(target.centre, dtype=np.float64) + self._up * reach

    def _go(self, point: Point) -> None:
        self.session.call(proto.go_to(point))
        self._last = point

    def _travel_to(self, clear: Point, travel: float) -> None:
        """Straight up from the last point to the travel height above every ball, across, and down."""
        up = self._up
        if self._last is not None:
            travel = max(travel, float(self._last @ up))
            self._go(self._last + up * (travel - float(self._last @ up)))
        self._go(clear + up * (travel - float(clear @ up)))
        self._go(clear)

    def _measure_ball(self, ball_id: str, target: BallTarget, wide: bool,
                      probes: list[ProbeRecord]) -> tuple[SphereFit | None, str]:
        s = self.settings
        up = self._up
        centre = np.asarray(target.centre, dtype=np.float64)
        clear = self._clear(target, wide)
        why = ""
        for _ in range(2):  # a poor fit is probed once more
            points = []
            back = s.approach_mm * (s.wide_factor if wide else 1.0)
            for surface, normal in probe_plan(centre, target.radius_mm, s.points, up, s.polar_deg):
                point = self._probe(ball_id, clear, surface, normal, back, probes)
                if point is None:
                    if self._last is None:
                        self._go(surface + normal * back)
                    self._go(clear)
                    return None, f"a point failed twice ({probes[-1].outcome})"
                points.append(point)
            self._go(clear)  # above the ball before the move to the next one
            fit = _fit(points, s.point_sigma_mm)
            expected = target.radius_mm + self.tip_radius_mm
            if fit.rms <= s.max_rms_mm and abs(fit.radius - expected) <= s.radius_tolerance_mm:
                return fit, ""
            why = (f"poor fit: rms {fit.rms * 1e3:.1f} µm, radius {fit.radius:.4f} mm where ball + tip is "
                   f"{expected:.4f} mm")
            logger.warning("I++ CMM: ball %s: %s; probing it once more", ball_id, why)
        return None, why

    def _probe(self, ball_id: str, clear: Point, surface: Point, normal: Point, back_mm: float,
               probes: list[ProbeRecord]) -> Point | None:
        """One PtMeas from the clearance point, then back out along its own line by `back_mm` (so the move to the
        next point cannot cut through the ball); retried once after a repairable error."""
        retreat = surface + normal * back_mm
        for attempt in (1, 2):
            try:
                if self._last is None:  # a failed PtMeas left the tip near the ball: out along its line first
                    self._go(retreat)
                self._go(clear)
                self._last = None  # the tip will be where the PtMeas leaves it, near the ball
                bodies = self.session.call(proto.pt_meas(surface, normal))
            except CMMServerError as error:
                probes.append(ProbeRecord(ball_id, surface, normal, None, self.tip_radius_mm, time.monotonic_ns(),
                                          error.number))
                if error.severity >= 3:
                    raise
                logger.warning("I++ CMM: ball %s, point try %d: %s", ball_id, attempt, error)
                if error.severity == 2:
                    self.session.call("ClearAllErrors()")
                continue
            point, tip = self._point(bodies)
            self.tip_radius_mm = tip
            probes.append(ProbeRecord(ball_id, surface, normal, point, tip, time.monotonic_ns()))
            self._go(retreat)
            return point
        return None

    def _point(self, bodies: list[str]) -> tuple[Point, float]:
        if len(bodies) != 1:
            raise self._protocol(f"PtMeas answered {len(bodies)} data lines, not one: {bodies!r}")
        try:
            values = proto.parse_point(bodies[0])
        except proto.IppLineError as exc:
            raise self._protocol(f"PtMeas answered a malformed point: {exc}") from None
        if not {"X", "Y", "Z", "ER"} <= set(values):
            raise self._protocol(f"PtMeas answered {bodies[0]!r} without the X(), Y(), Z(), ER() that "
                                 "OnPtMeasReport asked for")
        return np.array([values["X"][0], values["Y"][0], values["Z"][0]]), values["ER"][0]


def _text(body: str, method: str) -> str:
    try:
        items = proto.parse_items(body)
    except proto.IppLineError as exc:
        raise CMMProtocolError(f"{method} answered a malformed body: {exc}") from None
    if len(items) != 1 or not isinstance(items[0], proto.Text):
        raise CMMProtocolError(f"{method} answered {body!r}, not one quoted name per # line")
    return items[0].value


def _xyz(value: ArrayLike) -> tuple[float, float, float]:
    v = np.asarray(value, dtype=np.float64).reshape(3)
    if not np.isfinite(v).all():
        raise ValueError(f"a ball centre must be three finite numbers, got {v.tolist()}")
    return float(v[0]), float(v[1]), float(v[2])
