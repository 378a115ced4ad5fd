"""The outside rig's I++ DME server (spec 1.4.3): one session at a time over TCP, a probe on true tooling balls.

Every command is acknowledged (`&`) when read, fast-queue ones (E tags) too, then answered (`#` lines) and
completed (`%`), or ended by one `!` line. A PtMeas or GoTo axis left out is where the tip is. After an error of severity 2 or more only
ClearAllErrors, GetErrStatusE, GetXtdErrStatus, AbortE and EndSession are taken (others: 0514).
The probe's tip centre moves in straight lines (GoTo; PtMeas to its approach point first); a move that would
bring it within tip radius of a ball's surface is a collision (2504), one out of the machine volume 1008.
PtMeas(X, Y, Z, IJK) searches from `Approach` mm outside the nominal point along -IJK to `Search` mm past it;
the first touch is reported as the tip centre (ER() is the tip radius) with the CMM's noise, then the tip
retracts by `Retract` along IJK; no touch is 1006, surface not found.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from tests.outside_rig.ipp_lines import Call, IppError, LineError, number, parse_command, response

logger = logging.getLogger(__name__)
FAST = {"AbortE", "GetErrStatusE", "GetPropE", "SetPropE"}
AFTER_ERROR = {"ClearAllErrors", "GetErrStatusE", "GetXtdErrStatus", "AbortE", "EndSession"}
TOOLS = {"RefTool": 4.0, "Stylus_D4": 2.0}  # name: tip radius (mm)
VOLUME = (np.array([0.0, 0.0, 0.0]), np.array([5000.0, 5000.0, 2800.0]))  # mm, machine coordinates
REPORT_KEYS = ("X", "Y", "Z", "IJK", "ER", "Tool.A", "Tool.B", "Tool.C")
PARAMETERS = ("Tool.PtMeasPar.Approach", "Tool.PtMeasPar.Search", "Tool.PtMeasPar.Retract", "Tool.PtMeasPar.Speed",
              "Tool.PtMeasPar.Accel", "Tool.GoToPar.Speed", "Tool.GoToPar.Accel")
Balls = Callable[[], NDArray[np.float64]]  # the ball centres (K, 3) now, machine coordinates, mm


class Probe:
    """One session's machine: homed state, tool, probing parameters, where the tip is."""

    def __init__(self, balls: Balls, ball_radius_mm: float, noise_mm: float, seed: int) -> None:
        self.balls, self.ball_radius = balls, ball_radius_mm
        self.noise, self.rng = noise_mm, np.random.default_rng(seed)
        self.homed = True  # homed at the machine's console
        self.tip = np.array([2500.0, 2500.0, 2700.0])
        self.tool = "RefTool"
        self.params = dict(zip(PARAMETERS, (5.0, 5.0, 2.0, 10.0, 100.0, 100.0, 500.0), strict=True))
        self.report = list(REPORT_KEYS[:3])
        self.in_session = False
        self.error = 0  # the severity of an error not cleared yet

    # --- moves -----------------------------------------------------------------------------------------------

    def _clear_of_balls(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
        reach = self.ball_radius + TOOLS[self.tool]
        d = b - a
        for centre in self.balls():
            t = 0.0 if not d.any() else float(np.clip(np.dot(centre - a, d) / np.dot(d, d), 0.0, 1.0))
            if np.linalg.norm(a + t * d - centre) < reach - 1e-6:
                return False
        return True

    def move(self, target: NDArray[np.float64], method: str) -> None:
        if (target < VOLUME[0]).any() or (target > VOLUME[1]).any():
            raise IppError("1008", method)
        if not self._clear_of_balls(self.tip, target):
            raise IppError("2504", method)
        self.tip = target

    def pt_meas(self, nominal: NDArray[np.float64], normal: NDArray[np.float64]) -> dict[str, list[float]]:
        length = float(np.linalg.norm(normal))
        if length < 1e-9:
            raise IppError("1010", "PtMeas")
        n = normal / length
        start = nominal + n * self.params["Tool.PtMeasPar.Approach"]
        self.move(start, "PtMeas")
        travel = self.params["Tool.PtMeasPar.Approach"] + self.params["Tool.PtMeasPar.Search"]
        reach = self.ball_radius + TOOLS[self.tool]
        touch: float | None = None
        centre_hit = None
        for centre in self.balls():  # the tip centre on the line start - s·n meets the sphere |x - c| = reach
            w = start - centre
            b, c = float(np.dot(w, n)), float(np.dot(w, w)) - reach**2
            disc = b * b - c
            if disc < 0:
                continue
            s = b - np.sqrt(disc)  # the first contact along -n
            if 0.0 <= s <= travel and (touch is None or s < touch):
                touch, centre_hit = s, centre
        if touch is None or centre_hit is None:
            self.tip = start - n * travel
            raise IppError("1006", "PtMeas")
        hit = start - n * touch
        self.tip = hit + n * self.params["Tool.PtMeasPar.Retract"]
        measured = hit + self.rng.normal(0.0, self.noise, 3)
        outward = (hit - centre_hit) / np.linalg.norm(hit - centre_hit)
        return {"X": [measured[0]], "Y": [measured[1]], "Z": [measured[2]], "IJK": list(outward),
                "ER": [TOOLS[self.tool]], "Tool.A": [0.0], "Tool.B": [0.0], "Tool.C": [0.0]}

    # --- commands --------------------------------------------------------------------------------------------

    def run(self, call: Call) -> list[str]:
        """The data lines of one command; IppError for its failure."""
        name, args = call.name, call.args or []
        if name != "StartSession" and not self.in_session and not name.endswith("E"):
            raise IppError("0508", name)
        if self.error >= 2 and name not in AFTER_ERROR:
            raise IppError("0514", name)
        handler = getattr(self, f"_do_{name}", None)
        if handler is None:
            raise IppError("0501", name)
        out: list[str] = handler(name, args)
        return out

    def _do_StartSession(self, name: str, args: list[object]) -> list[str]:
        if self.in_session:
            raise IppError("0508", name)
        self.in_session, self.error = True, 0
        return []

    def _do_EndSession(self, name: str, args: list[object]) -> list[str]:
        self.in_session = False
        return []

    def _do_ClearAllErrors(self, name: str, args: list[object]) -> list[str]:
        self.error = 0
        return []

    def _do_GetErrStatusE(self, name: str, args: list[object]) -> list[str]:
        return [f"ErrStatus({1 if self.error else 0})"]

    def _do_GetXtdErrStatus(self, name: str, args: list[object]) -> list[str]:
        return [f"IsHomed({int(self.homed)})", f"IsUserEnabled({1})"]

    def _do_AbortE(self, name: str, args: list[object]) -> list[str]:
        return []

    def _do_GetDMEVersion(self, name: str, args: list[object]) -> list[str]:
        return ['DMEVersion("1.4")']

    def _do_IsHomed(self, name: str, args: list[object]) -> list[str]:
        return [f"IsHomed({int(self.homed)})"]

    def _do_Home(self, name: str, args: list[object]) -> list[str]:
        self.tip, self.homed = np.array([2500.0, 2500.0, 2700.0]), True
        return []

    def _do_EnumTools(self, name: str, args: list[object]) -> list[str]:
        return [f'"{tool}"' for tool in TOOLS]

    def _tool_arg(self, name: str, args: list[object]) -> str:
        if len(args) != 1 or not isinstance(args[0], str):
            raise IppError("0502", name)
        if args[0] not in TOOLS:
            raise IppError("1502", name)
        return args[0]

    def _do_ChangeTool(self, name: str, args: list[object]) -> list[str]:
        self.tool = self._tool_arg(name, args)
        return []

    def _do_SetTool(self, name: str, args: list[object]) -> list[str]:
        self.tool = self._tool_arg(name, args)
        return []

    def _do_SetCoordSystem(self, name: str, args: list[object]) -> list[str]:
        if len(args) != 1 or not isinstance(args[0], Call) or args[0].name != "MachineCsy":
            raise IppError("0509", name)  # this machine has no part alignment
        return []

    def _do_OnPtMeasReport(self, name: str, args: list[object]) -> list[str]:
        keys = [a.name for a in args if isinstance(a, Call) and a.args == []]
        if len(keys) != len(args) or not set(keys) <= set(REPORT_KEYS):
            raise IppError("0509", name)
        self.report = keys
        return []

    def _prop(self, name: str, args: list[object]) -> tuple[str, Call]:
        if len(args) != 1 or not isinstance(args[0], Call) or args[0].name not in self.params:
            raise IppError("0509", name)
        return args[0].name, args[0]

    def _do_SetProp(self, name: str, args: list[object]) -> list[str]:
        key, call = self._prop(name, args)
        values = call.numbers()
        if len(values) != 1 or not 0.0 < values[0] <= 1000.0:
            raise IppError("0502", name)
        self.params[key] = values[0]
        return []

    def _do_GetProp(self, name: str, args: list[object]) -> list[str]:
        key, call = self._prop(name, args)
        return [f"{call.name}({number(self.params[key])})"]

    def _point(self, name: str, args: list[object]) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """The point (an axis not given: where the tip is) and the IJK of a GoTo or PtMeas."""
        axes = {a.name: a.numbers() for a in args if isinstance(a, Call)}
        if len(axes) != len(args) or not set(axes) <= {"X", "Y", "Z", "IJK"} \
                or any(len(axes.get(k, [0])) != 1 for k in "XYZ") or len(axes.get("IJK", [0, 0, 0])) != 3:
            raise IppError("0502", name)
        ijk = axes.get("IJK")
        point = np.array([axes[k][0] if k in axes else self.tip[i] for i, k in enumerate("XYZ")])
        return point, None if ijk is None else np.array(ijk)

    def _do_GoTo(self, name: str, args: list[object]) -> list[str]:
        target, ijk = self._point(name, args)
        if ijk is not None:
            raise IppError("0502", name)
        self.move(target, name)
        return []

    def _do_PtMeas(self, name: str, args: list[object]) -> list[str]:
        nominal, ijk = self._point(name, args)
        if ijk is None:
            raise IppError("0502", name)
        if self.tool == "RefTool":
            raise IppError("0508", name)  # the reference is not a probe
        values = self.pt_meas(nominal, ijk)
        return [", ".join(f"{k}({', '.join(number(v) for v in values[k])})" for k in self.report)]


class IppServer:
    """Listens on `host:port` (0: any free port); `port` is the bound one. `start()`, `stop()`."""

    def __init__(self, balls: Balls, host: str = "127.0.0.1", port: int = 0, ball_radius_mm: float = 10.0,
                 noise_mm: float = 0.003, seed: int = 0) -> None:
        self._balls, self._radius, self._noise, self._seed = balls, ball_radius_mm, noise_mm, seed
        self._sock = socket.create_server((host, port))
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="outside-ipp", daemon=True)
        self.sessions = 0

    def start(self) -> IppServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._sock.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            self.sessions += 1
            with conn:  # one client at a time, as one machine serves one program
                self._session(conn, Probe(self._balls, self._radius, self._noise, self._seed + self.sessions))

    def _session(self, conn: socket.socket, probe: Probe) -> None:
        buffer = b""
        while True:
            try:
                chunk = conn.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                conn.sendall(self._answer(line + b"\n", probe))

    def _answer(self, line: bytes, probe: Probe) -> bytes:
        try:
            tag, call = parse_command(line)
        except LineError as exc:
            error = IppError(exc.number, "")
            probe.error = max(probe.error, error.severity)
            return response("E0000", "!", error.body())
        if tag.startswith("E") != (call.name in FAST):
            error = IppError("0001", call.name)
            probe.error = max(probe.error, error.severity)
            return response(tag, "!", error.body())
        out = response(tag, "&")
        try:
            data = probe.run(call)
        except IppError as error:
            if error.severity >= 2:
                probe.error = max(probe.error, error.severity)
            return out + response(tag, "!", error.body())
        return out + b"".join(response(tag, "#", body) for body in data) + response(tag, "%")
