"""`Simulator`: the stand-in hardware (plant + twelve CANopen nodes + CMM), in-process or as `stewart sim`.

    with Simulator(SimConfig(transport="virtual", channel="t1", seed=3)) as sim:
        with can.Bus(interface="virtual", channel="t1") as bus, LegNetwork(bus) as legs:
            ...                                    # the controller's code, unchanged
        sim.drop_encoder(2)                        # fault injection, legs 1-based
        sim.true_pose()                            # evaluation only

Transports: "virtual" (python-can virtual bus, same process), "slcan" (pseudo-terminals emulating serial
CAN adapters, for a sim in its own process), "socketcan" (a vcan interface). `endpoints()` says how a
controller connects: can_interface, can_channel, can_bitrate, cmm_port (+ extra slcan ports).
The true geometry goes to `truth_path` (geometry TOML) for evaluation only.
Threads: sim-timer, one receive thread per link, sim-cmm; all joined by `stop()`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

import kinematics
from drivers.can.network import enlarge_receive_buffer
from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import DeviceFileError
from drivers.canopen.rig import RigFileError, default_rig, load_rig
from sim_backend.cmm_server import CMMServer
from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer
from sim_backend.nodes import Frame, LegNodes
from sim_backend.plant import Plant, PlantConfig
from sim_backend.transports import BusLink, CallbackStation, Hub, SlcanPtyLink

TRANSPORTS = ("virtual", "slcan", "socketcan")
CMM_KINDS = ("serial", "ipp")  # the serial CMM on a pty, or an I++ DME server on a loopback TCP port
GUESS_SHIFT_MM = 2.0  # how far off the sim's rough CMM frame (the "tape measure" guess) is, at most, per axis
GUESS_TILT_RAD = math.radians(0.05)


class SimError(RuntimeError):
    """The simulator could not start (bad transport, no vcan, bad geometry)."""


@dataclass(frozen=True)
class SimConfig:
    """How to run the simulator: transport, channel, bit rate, seed, geometry, truth file, plant settings."""

    transport: str = "virtual"
    channel: str = "stewart-sim"  # virtual channel name, or socketcan interface (e.g. vcan0)
    bitrate: int = cp.BITRATE
    seed: int = 0
    geometry_path: str | None = None  # default: kinematics.default_geometry_path()
    truth_path: str | None = None
    plant: PlantConfig = field(default_factory=PlantConfig)
    slcan_ports: int = 1  # several adapters on the same bus (e.g. one for a logger)
    tick_s: float = 0.005
    rig_path: str | None = None  # the rig file whose devices the sim impersonates (default: ours)
    encoder_device: str | None = None  # or: one device file for all six encoders (node ids 1..6)
    cmm: str = "serial"  # one of CMM_KINDS
    probe: ProbeConfig = field(default_factory=ProbeConfig)  # the I++ CMM's ball, tip, noise, probing time


class Simulator:
    """The simulated hexapod and its hardware; a context manager (see the module docstring)."""

    def __init__(self, config: SimConfig | None = None, **overrides: Any) -> None:
        self.config = dataclasses.replace(config or SimConfig(), **overrides)
        if self.config.transport not in TRANSPORTS:
            raise SimError(f"unknown transport {self.config.transport!r}; choose one of {', '.join(TRANSPORTS)}")
        path = self.config.geometry_path or kinematics.default_geometry_path()
        self.nominal = kinematics.load_geometry(path)
        self.plant = Plant(self.nominal, self.config.seed, self.config.plant, time.monotonic_ns())
        self.hub = Hub()
        try:
            rig = load_rig(self.config.rig_path) if self.config.rig_path else default_rig(self.config.encoder_device)
        except (RigFileError, DeviceFileError) as exc:
            raise SimError(str(exc)) from exc
        self.nodes = LegNodes(self.plant, self._from_nodes, rig=rig)
        self._node_station = CallbackStation("nodes", self.nodes.deliver)
        self.hub.attach(self._node_station)
        if self.config.cmm not in CMM_KINDS:
            raise SimError(f"unknown CMM kind {self.config.cmm!r}; choose one of {', '.join(CMM_KINDS)}")
        self.cmm = CMMServer(self._measure_balls, self.config.plant.cmm_time_s, f"SIMCMM,{self.config.seed}")
        self.ipp: IppServer | None = None
        if self.config.cmm == "ipp":
            self.ipp = IppServer(self.true_balls, self.config.probe, self.config.seed)
        self.bus: can.BusABC | None = None
        self.links: list[BusLink | SlcanPtyLink] = []
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._started = False

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> Simulator:
        """Open the transport, boot the nodes, start the CMM and the timer."""
        if self._started:
            return self
        if self.config.truth_path:
            kinematics.save_geometry(self.true_geometry, self.config.truth_path,
                                     comment=f"TRUE geometry of the simulator (seed {self.config.seed}); "
                                             "for evaluation only, never read by the controller")
        kinematics.warm_up(self.true_geometry)
        if self.config.transport == "slcan":
            for k in range(max(1, self.config.slcan_ports)):
                self.links.append(SlcanPtyLink(self.hub, self.config.bitrate, name=f"slcan{k}"))
        else:
            try:
                if self.config.transport == "virtual":
                    self.bus = can.Bus(interface="virtual", channel=self.config.channel)
                else:
                    self.bus = can.Bus(interface="socketcan", channel=self.config.channel)
            except (OSError, can.CanError, ValueError) as exc:
                raise SimError(f"cannot open {self.config.transport} channel {self.config.channel!r}: {exc}; "
                               "for socketcan create it first: ip link add dev vcan0 type vcan && "
                               "ip link set up vcan0") from exc
            enlarge_receive_buffer(self.bus)  # real nodes do not lose a SYNC to a pause of this process
            self.links.append(BusLink(self.hub, self.bus))
        for link in self.links:
            self.hub.attach(link)
            link.start()
        self.cmm.start()
        if self.ipp is not None:
            self.ipp.start()
        self.nodes.boot()
        self._stop.clear()
        self._timer = threading.Thread(target=self._run_timer, name="sim-timer", daemon=True)
        self._timer.start()
        self._started = True
        return self

    def stop(self) -> None:
        """Stop all threads, close the ptys and the sim's own bus (idempotent)."""
        self._stop.set()
        if self._timer is not None:
            self._timer.join(timeout=5.0)
            self._timer = None
        for link in self.links:
            self.hub.detach(link)
            link.stop()
        self.links = []
        self.cmm.stop()
        if self.ipp is not None:
            self.ipp.stop()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        self._started = False

    def __enter__(self) -> Simulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run_timer(self) -> None:
        tick_s = self.config.tick_s
        next_tick = time.monotonic() + tick_s
        while True:
            fast = self.nodes.async_period_s  # asynchronous encoders: wake at their event timer
            if self._stop.wait(tick_s if fast is None else min(tick_s, fast)):
                return
            if fast is not None:
                self.nodes.emit_async()
            if time.monotonic() >= next_tick:
                next_tick = max(next_tick + tick_s, time.monotonic())
                self.nodes.tick()

    def _from_nodes(self, frames: list[Frame]) -> None:
        self.hub.transmit(self._node_station, frames)

    def _measure_balls(self) -> dict[str, NDArray[np.float64]]:
        with self.nodes.lock:
            self.plant.advance(time.monotonic_ns())
            return self.plant.ball_coordinates()

    # --- what a controller needs to connect ------------------------------------------------------------

    def endpoints(self) -> dict[str, Any]:
        """How to reach the sim: can_interface, can_channel, can_bitrate, cmm_port, and extras."""
        if self.config.transport == "slcan":
            ports = [link.port for link in self.links if isinstance(link, SlcanPtyLink)]
            channel = ports[0] if ports else ""
        else:
            ports, channel = [], self.config.channel
        return {
            "can_interface": self.config.transport, "can_channel": channel, "can_bitrate": self.config.bitrate,
            "cmm_port": self.ipp.url if self.ipp is not None else self.cmm.port,
            "cmm_frame_guess": self.cmm_frame_guess(), "can_channels": ports or [channel],
            "transport": self.config.transport,
            "seed": self.config.seed, "pid": os.getpid(), "truth": self.config.truth_path,
            "ball_ids": [f"P{k + 1}" for k in range(len(self.nominal.balls_platform))]
            + [f"B{k + 1}" for k in range(len(self.nominal.balls_base))],
        }

    def cmm_frame_guess(self) -> list[float]:
        """A rough pose of the base frame in the CMM frame (mm, degrees), as a user would measure it with a tape:
        the hidden one off by up to GUESS_SHIFT_MM and GUESS_TILT_RAD per axis (seeded)."""
        rng = np.random.default_rng(self.config.seed + 1)
        rpy = kinematics.euler_from_matrices(self.plant.cmm_rotation[None])[0]
        shift = self.plant.cmm_translation + rng.uniform(-GUESS_SHIFT_MM, GUESS_SHIFT_MM, 3)
        turn = rpy + rng.uniform(-GUESS_TILT_RAD, GUESS_TILT_RAD, 3)
        return [float(v) for v in shift] + [math.degrees(float(v)) for v in turn]

    def write_endpoints(self, path: str | os.PathLike[str]) -> None:
        """Write `endpoints()` as JSON, atomically."""
        kinematics.atomic_write_text(path, json.dumps(self.endpoints(), indent=2) + "\n")

    # --- truth (evaluation only) ---------------------------------------------------------------------

    @property
    def true_geometry(self) -> kinematics.Geometry:
        """The hidden true geometry."""
        return self.plant.true_geometry

    def true_pose(self) -> NDArray[np.float64]:
        """The platform's true pose now (6,) mm, rad."""
        with self.nodes.lock:
            self.plant.advance(time.monotonic_ns())
            return self.plant.true_pose()

    def true_readings(self) -> NDArray[np.float64]:
        """The true (noise-free) sensor readings now (6,) mm."""
        with self.nodes.lock:
            self.plant.advance(time.monotonic_ns())
            return self.plant.true_readings()

    def true_balls(self) -> dict[str, NDArray[np.float64]]:
        """The tooling balls now, noise-free, in the CMM frame (mm)."""
        with self.nodes.lock:
            self.plant.advance(time.monotonic_ns())
            return self.plant.ball_coordinates(noise=False)

    # --- fault injection (legs 1-based) ------------------------------------------------------------------

    def drop_encoder(self, leg: int, on: bool = True) -> None:
        """The encoder of `leg` stops answering SYNC."""
        self.nodes.set_encoder_fault(_leg(leg), dropped=on)

    def freeze_encoder(self, leg: int, on: bool = True) -> None:
        """The encoder of `leg` repeats its last TPDO (value and measurement counter frozen)."""
        self.nodes.set_encoder_fault(_leg(leg), frozen=on)

    def encoder_alarm(self, leg: int, on: bool = True) -> None:
        """The encoder of `leg` sets its alarm bit and sends EMCY 0x7305 (reset EMCY when cleared)."""
        self.nodes.set_encoder_fault(_leg(leg), alarm=on)

    def stop_heartbeat(self, node_id: int, on: bool = True) -> None:
        """Node `node_id` stops (on=False: resumes) sending heartbeats."""
        self.nodes.set_heartbeat_silent(node_id, on)

    def send_emcy(self, node_id: int, code: int = cp.EMCY_GENERIC, register: int = 0x01,
                  fault: bool = True) -> None:
        """Node `node_id` sends an EMCY; a drive with `fault` also goes to FAULT."""
        self.nodes.send_emcy(node_id, code, register, fault=fault)

    def stick_leg(self, leg: int, on: bool = True) -> None:
        """Leg `leg` sticks: it stops moving and its drive faults with a following error."""
        self.nodes.set_leg_stuck(_leg(leg), on)

    def clear_faults(self) -> None:
        """Undo every injected fault (drive faults stay latched until the host resets them)."""
        for leg in range(1, cp.LEGS + 1):
            self.nodes.set_encoder_fault(leg - 1, dropped=False, frozen=False, alarm=False)
            self.nodes.set_leg_stuck(leg - 1, False)
        for node_id in self.nodes.nodes:
            self.nodes.set_heartbeat_silent(node_id, False)
        self.cmm.inject(corrupt=0, truncate=0, garbage=0, overlong=0, notfound=0, delay_s=0.0)
        if self.ipp is not None:
            self.ipp.inject(surface_not_found=0, collision=0, drop=0)

    def ipp_fault(self, **faults: int) -> None:
        """The I++ CMM's next PtMeas fail: surface_not_found=N (1006), collision=N (2504), drop=N (connection)."""
        if self.ipp is None:
            raise ValueError("the simulator runs the serial CMM; start it with --cmm ipp for I++ faults")
        self.ipp.inject(**faults)

    def ipp_stats(self) -> dict[str, Any]:
        """What the I++ server saw: violations and errors by number, points, sessions ended, connections."""
        if self.ipp is None:
            raise ValueError("the simulator runs the serial CMM, not I++")
        return {"violations": dict(self.ipp.violations), "errors": dict(self.ipp.errors),
                "points": self.ipp.stats.points, "sessions_ended": self.ipp.stats.sessions_ended,
                "connections": self.ipp.connections}

    def cmm_fault(self, **faults: float) -> None:
        """Spoil the next CMM answers: corrupt=N, truncate=N, garbage=N, overlong=N, notfound=N, delay_s=S."""
        self.cmm.inject(**faults)

    def cmm_measurements(self) -> int:
        """How many measurements the CMM has answered so far (a campaign's progress, seen from the rig)."""
        return self.cmm.measurements


CONTROL_CALLS = frozenset({
    "drop_encoder", "freeze_encoder", "encoder_alarm", "stop_heartbeat", "send_emcy", "stick_leg", "cmm_fault",
    "clear_faults", "true_pose", "true_readings", "true_balls", "endpoints", "cmm_measurements", "ipp_fault",
    "ipp_stats",
})


def control_call(sim: Simulator, request: dict[str, Any]) -> dict[str, Any]:
    """Run one control request {"call": NAME, "args": [...], "kwargs": {...}} (fault hooks, truth for tests)."""
    name = request.get("call")
    if name not in CONTROL_CALLS:
        return {"ok": False, "error": f"unknown call {name!r}; allowed: {', '.join(sorted(CONTROL_CALLS))}"}
    try:
        result = getattr(sim, str(name))(*request.get("args", []), **request.get("kwargs", {}))
    except (TypeError, ValueError, KeyError) as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    return {"ok": True, "result": _jsonable(result)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


def _leg(leg: int) -> int:
    if not 1 <= leg <= cp.LEGS:
        raise ValueError(f"leg must be 1..{cp.LEGS}, got {leg}")
    return leg - 1
