"""The methods of the simulated I++ server, one session's state, written from the specification (1.4.3).

`Session.execute(command)` runs one command of the normal queue and returns the bodies of its `#` lines, or
raises MethodError with the specification's error number (the connection in sim_backend/ipp_server.py
answers it). The machine's own state (homed, tool, tip position) outlives the session.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.cmm import ipp_protocol as proto
from sim_backend.ipp_machine import Machine, ProbeConfig

_IN_ERROR_STATE = frozenset({"ClearAllErrors", "GetErrStatusE", "GetXtdErrStatus", "AbortE"})
_REPORTED = ("X", "Y", "Z", "IJK", "ER")
_PROPS = {f"Tool.PtMeasPar.{k}": k for k in ("Approach", "Search", "Retract", "Speed", "Accel")}


class MethodError(Exception):
    """A command failed with the specification's error `number` ("drop": the connection is to be cut)."""

    def __init__(self, number: str) -> None:
        self.number = number
        super().__init__(number)


@dataclass
class ServerStats:
    """What the server did: points probed, sessions ended with EndSession, commands run by method."""

    points: int = 0
    sessions_ended: int = 0
    methods: Counter[str] = field(default_factory=Counter)


class Session:
    """One client's session on the machine: started or not, the error state, the point report format."""

    def __init__(self, machine: Machine, config: ProbeConfig, stats: ServerStats, take_fault: Callable[[], str],
                 abort: threading.Event) -> None:
        self.machine = machine
        self.config = config
        self.stats = stats
        self.take_fault = take_fault
        self.abort = abort
        self.session = False
        self.error_state = False
        self.report: tuple[str, ...] = ("X", "Y", "Z")

    def execute(self, command: proto.Command) -> list[str]:
        """The bodies of the `#` lines of one command; MethodError with the error number."""
        name, args = command.name, command.args
        if self.error_state and name not in _IN_ERROR_STATE:
            raise MethodError("0514")
        if name not in _METHODS:
            raise MethodError("0501")
        if (name == "StartSession") == self.session and name != "ClearAllErrors":
            raise MethodError("0508")  # StartSession twice, or anything before it
        return _METHODS[name](self, args)

    def _no_args(self, args: tuple[proto.Value, ...]) -> None:
        if args:
            raise MethodError("0502")

    def start_session(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        self.session = True
        return []

    def end_session(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        self.session = False
        self.stats.sessions_ended += 1
        return []

    def clear_all_errors(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        self.error_state = False
        return []

    def is_homed(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        return [f"IsHomed({int(self.machine.homed)})"]

    def home(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        self.machine.homed = True
        return []

    def get_dme_version(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        return ['DMEVersion("1.4")']

    def enum_tools(self, args: tuple[proto.Value, ...]) -> list[str]:
        self._no_args(args)
        return [proto.quote(t) for t in self.config.tools]

    def change_tool(self, args: tuple[proto.Value, ...]) -> list[str]:
        if len(args) != 1 or not isinstance(args[0], proto.Text):
            raise MethodError("0502")
        if args[0].value not in self.config.tools:
            raise MethodError("1502")
        self.machine.tool = args[0].value
        return []

    def set_coord_system(self, args: tuple[proto.Value, ...]) -> list[str]:
        if len(args) != 1 or not isinstance(args[0], proto.Call) or args[0].args is not None:
            raise MethodError("0502")
        if args[0].name != "MachineCsy":
            raise MethodError("0509")  # only the machine's own frame: no part alignment in this simulator
        return []

    def on_pt_meas_report(self, args: tuple[proto.Value, ...]) -> list[str]:
        keys = []
        for arg in args:
            if not isinstance(arg, proto.Call) or arg.args != () or arg.name not in proto.POINT_KEYS or arg.name in keys:
                raise MethodError("0502")
            if arg.name not in _REPORTED:
                raise MethodError("0506")  # R and the tool angles: not reported by this simulator
            keys.append(arg.name)
        self.report = tuple(keys)
        return []

    def set_prop(self, args: tuple[proto.Value, ...]) -> list[str]:
        if len(args) != 1 or not isinstance(args[0], proto.Call) or args[0].args is None:
            raise MethodError("0502")
        key = _PROPS.get(args[0].name)
        if key is None:
            raise MethodError("0510")
        values = args[0].args
        if len(values) != 1 or not isinstance(values[0], proto.Number) or not values[0].value > 0:
            raise MethodError("0509")
        self.machine.params[key] = values[0].value
        return []

    def get_prop(self, args: tuple[proto.Value, ...]) -> list[str]:
        if len(args) != 1 or not isinstance(args[0], proto.Call) or args[0].args != ():
            raise MethodError("0502")
        key = _PROPS.get(args[0].name)
        if key is None:
            raise MethodError("0510")
        return [f"{args[0].name}({self.machine.params[key]:.5f})"]

    def _xyz(self, args: tuple[proto.Value, ...], need_ijk: bool) -> tuple[dict[str, float], np.ndarray | None]:
        found: dict[str, float] = {}
        ijk = None
        for arg in args:
            if not isinstance(arg, proto.Call) or arg.args is None or arg.name in found:
                raise MethodError("0502")
            numbers = [a.value for a in arg.args if isinstance(a, proto.Number)]
            if len(numbers) != len(arg.args):
                raise MethodError("0502")
            if arg.name in ("X", "Y", "Z") and len(numbers) == 1:
                found[arg.name] = numbers[0]
            elif arg.name == "IJK" and len(numbers) == 3 and need_ijk and ijk is None:
                ijk = np.array(numbers)
            else:
                raise MethodError("0502")
        if need_ijk and (len(found) != 3 or ijk is None):
            raise MethodError("0502")  # a PtMeas in this simulator names its whole nominal point and direction
        if not need_ijk and not found:
            raise MethodError("0502")
        return found, ijk

    def _ready(self) -> None:
        if not self.machine.homed:
            raise MethodError("0508")
        if self.machine.tool not in self.config.tools or self.machine.tool == "RefTool":
            raise MethodError("1503")

    def go_to(self, args: tuple[proto.Value, ...]) -> list[str]:
        found, _ = self._xyz(args, need_ijk=False)
        self._ready()
        machine = self.machine
        target = np.array([found.get(a, machine.position[k]) for k, a in enumerate("XYZ")])
        error = machine.move(target)
        if error:
            raise MethodError(error)
        return []

    def pt_meas(self, args: tuple[proto.Value, ...]) -> list[str]:
        found, ijk = self._xyz(args, need_ijk=True)
        assert ijk is not None
        if not np.linalg.norm(ijk) > 1e-9:
            raise MethodError("1010")
        self._ready()
        fault = self.take_fault()
        if fault:
            raise MethodError(fault)
        if self.config.probe_time_s > 0 and self.abort.wait(self.config.probe_time_s):
            return []  # AbortE came while probing
        surface = np.array([found["X"], found["Y"], found["Z"]])
        point, error = self.machine.probe(surface, ijk)
        if point is None:
            raise MethodError(error)
        self.stats.points += 1
        normal = ijk / np.linalg.norm(ijk)
        values = {"X": [point[0]], "Y": [point[1]], "Z": [point[2]], "IJK": list(normal),
                  "ER": [self.config.tip_radius_mm]}
        return [", ".join(f"{k}({', '.join(f'{v:.6f}' for v in values[k])})" for k in self.report)]


_METHODS = {
    "StartSession": Session.start_session, "EndSession": Session.end_session,
    "ClearAllErrors": Session.clear_all_errors, "IsHomed": Session.is_homed, "Home": Session.home,
    "GetDMEVersion": Session.get_dme_version, "EnumTools": Session.enum_tools,
    "ChangeTool": Session.change_tool, "SetCoordSystem": Session.set_coord_system,
    "OnPtMeasReport": Session.on_pt_meas_report, "SetProp": Session.set_prop,
    "GetProp": Session.get_prop, "GoTo": Session.go_to, "PtMeas": Session.pt_meas,
}
