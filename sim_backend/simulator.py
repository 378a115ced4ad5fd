"""`Simulator`: the stand-in hardware (plant + twelve CANopen nodes + CMM), in-process or as `stewart sim`.

    with Simulator(SimConfig(transport="virtual", channel="t1", seed=3)) as sim:
        with can.Bus(interface="virtual", channel="t1") as bus, LegNetwork(bus) as legs:
            ...                                    # the controller's code, unchanged
        sim.drop_encoder(2)                        # fault injection, legs 1-based
        sim.true_pose()                            # evaluation only

Transports: "virtual" (python-can virtual bus, same process), "slcan" (pseudo-terminals emulating serial
CAN adapters, for a sim in its own process), "socketcan" (a vcan interface). `endpoints()` says how a
controller connects: can_interface, can_channel, can_bitrate, cmm_port (+ extra slcan ports). A rig of several
buses gets a `Hub` and a transport per bus (a pty each, or a virtual or vcan channel each: `channels`), and
`endpoints()["buses"]` says how to reach each; its nodes hear and answer on their own bus only.
The true geometry goes to `truth_path` (geometry TOML) for evaluation only. With `bus_timing` a frame holds its bus
for its bits at the bus's bit rate, with arbitration by id (sim_backend.bus_timing, one wire per hub);
`bus_timing()` gives each wire's figures.
Threads: sim-timer, one receive thread per link, sim-cmm, sim-wire-BUS with bus timing; all joined by `stop()`.
"""

from __future__ import annotations

import dataclasses
import functools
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
from drivers.canopen.rig import RigFileError, default_rig, frame_routes, load_rig
from sim_backend.bus_timing import BusTiming
from sim_backend.cmm_server import CMMServer
from sim_backend.control import CONTROL_CALLS as CONTROL_CALLS
from sim_backend.control import control_call as control_call
from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer
from sim_backend.nodes import Frame, LegNodes
from sim_backend.plant import Plant, PlantConfig
from sim_backend.transports import BusLink, CallbackStation, Hub, SlcanPtyLink, bus_channels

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
    channels: tuple[str, ...] = ()  # a rig of several buses: the channel of each (default: derived from channel)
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
    bus_timing: bool = False  # frames take their bit time on the wire, arbitrated by id (default: no time at all)


class Simulator:
    """The simulated hexapod and its hardware; a context manager (see the module docstring)."""

    def __init__(self, config: SimConfig | None = None, **overrides: Any) -> None:
        self.config = dataclasses.replace(config or SimConfig(), **overrides)
        if self.config.transport not in TRANSPORTS:
            raise SimError(f"unknown transport {self.config.transport!r}; choose one of {', '.join(TRANSPORTS)}")
        path = self.config.geometry_path or kinematics.default_geometry_path()
        self.nominal = kinematics.load_geometry(path)
        self.plant = Plant(self.nominal, self.config.seed, self.config.plant, time.monotonic_ns())
        try:
            rig = load_rig(self.config.rig_path) if self.config.rig_path else default_rig(self.config.encoder_device)
        except (RigFileError, DeviceFileError) as exc:
            raise SimError(str(exc)) from exc
        self.rig = rig
        self.bus_names = tuple(b.name for b in rig.buses)
        self.hubs = {name: Hub() for name in self.bus_names}  # one simulated bus each
        self.hub = self.hubs[self.bus_names[0]]
        self.nodes = LegNodes(self.plant, self._from_nodes, rig=rig)
        several = len(self.bus_names) > 1
        self._routes = frame_routes(rig) if several else None
        self._stations = {name: CallbackStation(f"nodes-{name}" if several else "nodes",
                                                functools.partial(self.nodes.deliver, bus=name) if several
                                                else self.nodes.deliver) for name in self.bus_names}
        self._node_station = self._stations[self.bus_names[0]]
        for name, hub in self.hubs.items():
            hub.attach(self._stations[name])
        if self.config.cmm not in CMM_KINDS:
            raise SimError(f"unknown CMM kind {self.config.cmm!r}; choose one of {', '.join(CMM_KINDS)}")
        self.cmm = CMMServer(self._measure_balls, self.config.plant.cmm_time_s, f"SIMCMM,{self.config.seed}")
        self.ipp: IppServer | None = None
        if self.config.cmm == "ipp":
            self.ipp = IppServer(self.true_balls, self.config.probe, self.config.seed)
        self.bus: can.BusABC | None = None  # the first bus's python-can bus (virtual, socketcan)
        self.can_buses: list[can.BusABC] = []  # every bus's
        self.links: list[BusLink | SlcanPtyLink] = []
        self.bus_links: dict[str, list[BusLink | SlcanPtyLink]] = {}  # per bus, the links of its hub
        self.wires: dict[str, BusTiming] = {}  # per bus, with bus_timing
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
        try:
            self._open_links()
        except SimError:  # the buses opened before the one that did not
            for bus in self.can_buses:
                bus.shutdown()
            self.bus, self.can_buses, self.links, self.bus_links = None, [], [], {}
            raise
        if self.config.bus_timing:
            for name, bitrate in zip(self.bus_names, self._bitrates(), strict=True):
                wire = self.wires[name] = BusTiming(self.hubs[name].fan_out, bitrate, name,
                                                    per_id_sources=(self._stations[name],))
                self.hubs[name].wire = wire
                wire.start()
        for name, links in self.bus_links.items():
            for link in links:
                self.hubs[name].attach(link)
                link.start()
        self.cmm.start()
        if self.ipp is not None:
            self.ipp.start()
        self.nodes.boot()
        self._stop.clear()
        self._timer = threading.Thread(target=self._run_timer, name="sim-timer", daemon=True)
        self._timer.start()
        for wire in self.wires.values():
            wire.stats(reset=True)  # the figures of the running simulator, not of its start
        self._started = True
        return self

    def stop(self) -> None:
        """Stop all threads, close the ptys and the sim's own bus (idempotent)."""
        self._stop.set()
        if self._timer is not None:
            self._timer.join(timeout=5.0)
            self._timer = None
        for name, links in self.bus_links.items():
            for link in links:
                self.hubs[name].detach(link)
                link.stop()
        self.links, self.bus_links = [], {}
        for name, wire in self.wires.items():
            wire.stop()
            self.hubs[name].wire = None
        self.wires = {}
        self.cmm.stop()
        if self.ipp is not None:
            self.ipp.stop()
        for bus in self.can_buses:
            bus.shutdown()
        self.bus, self.can_buses = None, []
        self._started = False

    def _open_links(self) -> None:
        """The transport of each bus: its slcan ptys, or its python-can bus (virtual, socketcan)."""
        several = len(self.bus_names) > 1
        for name, channel, bitrate in zip(self.bus_names, self.channels(), self._bitrates(), strict=True):
            hub, links = self.hubs[name], self.bus_links.setdefault(name, [])
            if self.config.transport == "slcan":
                links += [SlcanPtyLink(hub, bitrate, name=f"slcan-{name}{k}" if several else f"slcan{k}")
                          for k in range(max(1, self.config.slcan_ports))]
            else:
                try:
                    bus = can.Bus(interface=self.config.transport, channel=channel)
                except (OSError, can.CanError, ValueError) as exc:
                    raise SimError(f"cannot open {self.config.transport} channel {channel!r}: {exc}; for socketcan "
                                   f"create it first: ip link add dev {channel} type vcan && ip link set up "
                                   f"{channel}") from exc
                self.can_buses.append(bus)
                self.bus = self.can_buses[0]
                enlarge_receive_buffer(bus)  # real nodes do not lose a SYNC to a pause of this process
                links.append(BusLink(hub, bus, name=f"bus-{name}" if several else "bus"))
            self.links += links

    def channels(self) -> list[str]:
        """The virtual or socketcan channel of each bus (sim_backend.transports.bus_channels)."""
        try:
            return bus_channels(self.config.transport, self.config.channel, self.config.channels, self.bus_names)
        except ValueError as exc:
            raise SimError(str(exc)) from None

    def _bitrates(self) -> list[int]:
        return [b.bitrate or self.config.bitrate for b in self.rig.buses]

    def disconnect_bus(self, bus: str, on: bool = True) -> None:
        """Unplug (on=False: plug back) the host's side of bus `bus`: no frame passes either way; its nodes run on."""
        if bus not in self.hubs:
            raise ValueError(f"no bus {bus!r}; the rig's buses are {', '.join(self.bus_names)}")
        hub = self.hubs[bus]
        for link in self.bus_links.get(bus, []):
            hub.detach(link)
            link.hub = Hub() if on else hub  # what the host sends reaches a bus with no one on it
            if not on:
                hub.attach(link)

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
        routes = self._routes
        if routes is None:
            self.hub.transmit(self._node_station, frames)
            return
        batches: dict[str, list[Frame]] = {}
        for frame in frames:  # a node's frames on its bus
            for k in routes[frame[0] & 0x7FF]:
                batches.setdefault(self.bus_names[k], []).append(frame)
        for name, batch in batches.items():
            self.hubs[name].transmit(self._stations[name], batch)

    def _measure_balls(self) -> dict[str, NDArray[np.float64]]:
        with self.nodes.lock:
            self.plant.advance(time.monotonic_ns())
            return self.plant.ball_coordinates()

    # --- what a controller needs to connect ------------------------------------------------------------

    def endpoints(self) -> dict[str, Any]:
        """How to reach the sim: can_interface, can_channel, can_bitrate, cmm_port, and extras."""
        buses = []
        for name, channel, bitrate in zip(self.bus_names, self.channels(), self._bitrates(), strict=True):
            ports = [link.port for link in self.bus_links.get(name, []) if isinstance(link, SlcanPtyLink)]
            if self.config.transport == "slcan":
                channel = ports[0] if ports else ""
            buses.append({"bus": name, "can_interface": self.config.transport, "can_channel": channel,
                          "can_bitrate": bitrate, "can_channels": ports or [channel]})
        first = buses[0]
        return {
            "can_interface": self.config.transport, "can_bitrate": first["can_bitrate"],
            "can_channel": ",".join(str(b["can_channel"]) for b in buses),  # one per bus, as --can-channel takes
            "can_channels": first["can_channels"] if len(buses) == 1 else [b["can_channel"] for b in buses],
            "buses": buses, "cmm_port": self.ipp.url if self.ipp is not None else self.cmm.port,
            "cmm_frame_guess": self.cmm_frame_guess(),
            "transport": self.config.transport, "bus_timing": self.config.bus_timing,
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

    def bus_timing(self, reset: bool = False) -> dict[str, Any]:
        """The wire's figures per bus (sim_backend.bus_timing): {"buses": [{"bus", "load_pct", "peak_load_pct",
        "mean_load_pct", "longest_delay_us", "queued", "max_queued", "dropped", ...}]}; `reset`: start the peaks
        again."""
        if not self.wires:
            raise ValueError("the simulator runs without bus timing; start it with --bus-timing")
        return {"buses": [wire.stats(reset) for wire in self.wires.values()]}

    def cmm_measurements(self) -> int:
        """How many measurements the CMM has answered so far (a campaign's progress, seen from the rig)."""
        return self.cmm.measurements


def _leg(leg: int) -> int:
    if not 1 <= leg <= cp.LEGS:
        raise ValueError(f"leg must be 1..{cp.LEGS}, got {leg}")
    return leg - 1
