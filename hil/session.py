"""Connections of a run: the CAN bus and leg network, the CMM, and the embedded simulator process.

Only the CLI layer opens buses (DESIGN.md): `open_hardware` is a context manager that opens the python-can bus
(one per bus of a rig of several, `Endpoints.channels`) in a `with` block, starts the leg nodes and opens the CMM;
drivers receive what it opened. `SimProcess` runs
`stewart sim` as a separate process over slcan on pseudo-terminals, exactly as a real USB adapter would be
reached, and reports its endpoints.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drivers.can.network import enlarge_receive_buffer
from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.rig import Rig, RigBus, load_rig
from drivers.cmm import AnyCMM, IppSettings, open_cmm

logger = logging.getLogger(__name__)
PR_SET_PDEATHSIG = 1
# A serial read returns as soon as a byte arrives; python-can's 1 ms default only makes the receive thread
# wake a thousand times a second for nothing (CPU that real-time threads must not waste).
SLCAN_READ_TIMEOUT_S = 0.05
FAST_INTERFACES = {"slcan": "stewart_slcan"}  # drivers.can.slcan.FastSlcanBus
CONTROLLER_HEARTBEAT_S = 0.1
DRIVE_WATCHDOG_MS = 500  # 5 heartbeats: longer than the stalls this machine rides through, far below a person
NMT_WAIT_S = 3.0  # start-up: every node in the NMT state asked for
SDO_TIMEOUT_S = 0.3  # each SDO answer at start-up (canopen's default)
WIRE_LINE = "stewart sim: wire "  # `stewart sim --bus-timing` ends with the wire's figures, one such line per bus


class SessionError(Exception):
    """The hardware or the simulator could not be reached; says what to check."""


@dataclass(frozen=True)
class Endpoints:
    """How to reach the platform: python-can interface, channel and bit rate, and the CMM port or URL. A rig of
    several buses: one channel per bus in `can_channel`, comma-separated in the rig's order (and one interface
    for all, or one per bus, in `can_interface`)."""

    can_interface: str
    can_channel: str
    can_bitrate: int
    cmm_port: str
    bus_options: tuple[tuple[str, Any], ...] = ()  # extra python-can Bus keyword arguments
    rig: str | None = None  # the rig file (node ids, device files); None: our own legs (drivers/canopen/eds/)
    ipp: IppSettings | None = None  # how to measure when cmm_port is an I++ server (ipp://HOST:PORT)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Endpoints:
        """From the endpoints JSON written by `stewart sim` (a simulated adapter needs no settle time)."""
        options = (("sleep_after_open", 0),) if data["can_interface"] == "slcan" else ()
        buses = data.get("buses") or [data]  # one channel per bus (an older simulator: one bus)
        return cls(",".join(str(b["can_interface"]) for b in buses), ",".join(str(b["can_channel"]) for b in buses),
                   int(data["can_bitrate"]), str(data["cmm_port"]), options)

    def channels(self, rig: Rig | None) -> list[tuple[str, str, str, int]]:
        """(bus name, python-can interface, channel, bit rate) of each CAN channel to open: one for all buses of
        the rig (they share its wire), or one per bus; SessionError for a count that fits neither."""
        buses = rig.buses if rig is not None else (RigBus(),)
        names = [b.name for b in buses]
        channels = [c.strip() for c in self.can_channel.split(",")]
        interfaces = [i.strip() for i in self.can_interface.split(",")]
        if len(channels) not in (1, len(buses)) or len(interfaces) not in (1, len(channels)):
            raise SessionError(f"{len(channels)} CAN channels ({self.can_channel}) and {len(interfaces)} interfaces "
                               f"({self.can_interface}) for a rig of {len(buses)} buses ({', '.join(names)}). Fix: "
                               "give one channel per bus in the rig's order (--can-channel can0,can1), or one for "
                               "all; one interface for all, or one per channel")
        interfaces *= len(channels) // len(interfaces)
        if len(channels) == 1:
            bitrate = buses[0].bitrate if len(buses) == 1 and buses[0].bitrate else self.can_bitrate
            return [("+".join(names), interfaces[0], channels[0], bitrate)]
        return [(b.name, i, c, b.bitrate or self.can_bitrate) for b, i, c in zip(buses, interfaces, channels,
                                                                               strict=True)]


def resolve_can(interface: str | None, channel: str | None, rig_path: str | None) -> tuple[str | None, str | None]:
    """The command line's --can-interface and --can-channel, each filled in from the rig file's [[rig.bus]]
    interface / channel keys when not given (None where neither says it)."""
    if (interface and channel) or not rig_path:
        return interface, channel
    buses = load_rig(rig_path).buses

    def from_rig(key: str) -> str | None:
        values = [getattr(b, key) for b in buses]
        return ",".join(values) if all(values) else None
    return interface or from_rig("interface"), channel or from_rig("channel")


@contextlib.contextmanager
def open_hardware(endpoints: Endpoints, cmm_timeout_s: float = 5.0, time_scale: float = 1.0,
                  strokes_mm: Sequence[tuple[float, float]] | None = None,
                  ) -> Iterator[tuple[can.BusABC, LegNetwork, AnyCMM]]:
    """Open the bus, start the leg network (nodes OPERATIONAL) and open the CMM; closes all on exit.

    `time_scale`: the start-up waits (NMT states, SDO answers) and the drives' watchdog that many times
    longer (a slow machine). `strokes_mm`: per leg (lowest, highest) reading, the drives' position limits.
    """
    if endpoints.rig:
        load_rig(endpoints.rig)  # a bad rig or device file first, as open_legs does
    # The CMM before the bus: an unreachable one is said at once, not after the legs' start-up.
    # retries=0: the campaign retries a failed measurement itself (CampaignConfig.cmm_tries)
    with open_cmm(endpoints.cmm_port, cmm_timeout_s, 0, endpoints.ipp) as cmm, \
            open_legs(endpoints, time_scale, strokes_mm) as (bus, legs):
        yield bus, legs, cmm


@contextlib.contextmanager
def open_legs(endpoints: Endpoints, time_scale: float = 1.0, strokes_mm: Sequence[tuple[float, float]] | None = None,
              ) -> Iterator[tuple[can.BusABC, LegNetwork]]:
    """Open the bus and start the leg network (nodes OPERATIONAL), without a CMM (open_hardware has one)."""
    rig = load_rig(endpoints.rig) if endpoints.rig else None  # a bad rig or device file: before the bus opens
    with contextlib.ExitStack() as stack:
        buses = [stack.enter_context(_open_bus(endpoints, *channel)) for channel in endpoints.channels(rig)]
        with LegNetwork(buses if len(buses) > 1 else buses[0], rig=rig) as legs:
            # PDO layouts are configured and checked by SDO before any PDO flows (docs/can-protocol.md,
            # "Bringing your own devices"): a mismatch stops here with one line per object.
            legs.record_startup()  # the start-up's frames go to the log with the first cycle's
            legs.set_sdo_timeout(SDO_TIMEOUT_S * time_scale, time_scale)
            legs.preoperational_nodes()
            legs.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, NMT_WAIT_S * time_scale)
            legs.check_devices(strokes_mm)
            legs.start_nodes()
            legs.wait_nmt_state(cp.NMTState.OPERATIONAL, NMT_WAIT_S * time_scale)
            # The drives hold on their own if this process falls silent (docs/can-protocol.md, "Drive
            # watchdog"); a thread beats from here until the loop's cycle takes the heartbeat over.
            # Beating before the reset: a drive still watching a previous session's heartbeat (same node id)
            # would otherwise trip after the reset, before this session's first beat.
            legs.start_heartbeat(CONTROLLER_HEARTBEAT_S)
            legs.reset_watchdog_faults()  # left by a previous session's end: its heartbeat stopped
            legs.configure_drive_watchdog(min(round(DRIVE_WATCHDOG_MS * time_scale), 0xFFFF))
            yield buses[0], legs


@contextlib.contextmanager
def _open_bus(endpoints: Endpoints, name: str, interface: str, channel: str, bitrate: int) -> Iterator[can.BusABC]:
    """One python-can bus, shut on exit (an unplugged adapter that cannot be shut is logged, not raised)."""
    # Same wire protocol and arguments; python-can's own slcan reader costs ~0.3 ms of CPU per SYNC.
    fast = FAST_INTERFACES.get(interface, interface)
    options = dict(endpoints.bus_options)
    if fast == "stewart_slcan":
        options.setdefault("timeout", SLCAN_READ_TIMEOUT_S)
    try:
        bus = can.Bus(interface=fast, channel=channel, bitrate=bitrate, **options)
    except (can.CanError, OSError, ValueError) as error:
        of = f" (bus {name} of the rig)" if "," in endpoints.can_channel else ""
        raise SessionError(f"cannot open CAN interface {interface!r} channel {channel!r}{of}: {error}. Fix: check "
                           "--can-interface/--can-channel, the adapter and its driver") from error
    enlarge_receive_buffer(bus)  # SocketCAN: frames wait through a host pause instead of being dropped
    try:
        yield bus
    finally:
        try:
            bus.shutdown()
        except (can.CanError, OSError) as error:  # an unplugged adapter cannot be closed cleanly: say so, go on
            logger.warning("closing CAN interface %s %s failed: %s", interface, channel, error)


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to SIGTERM it when the controller dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass  # not Linux: the sim then outlives a killed controller until it is stopped by hand


class SimProcess:
    """`stewart sim` in its own process over slcan-pty; a context manager that yields its Endpoints."""

    def __init__(self, seed: int = 0, geometry: str | None = None, truth: str | os.PathLike[str] | None = None,
                 transport: str = "slcan", extra_args: tuple[str, ...] = (), startup_timeout_s: float = 60.0) -> None:
        self.seed = seed
        self.geometry = geometry
        self.truth = None if truth is None else os.fspath(truth)
        self.transport = transport
        self.extra_args = extra_args
        self.startup_timeout_s = startup_timeout_s
        self.process: subprocess.Popen[bytes] | None = None
        self._folder: tempfile.TemporaryDirectory[str] | None = None
        self.info: dict[str, Any] = {}
        self.wire_lines: list[str] = []  # after stop(): the wire's figures of a sim with --bus-timing

    def start(self) -> Endpoints:
        """Start the process and wait for its endpoints file."""
        self._folder = tempfile.TemporaryDirectory(prefix="stewart-sim-")
        endpoints = Path(self._folder.name) / "endpoints.json"
        log = Path(self._folder.name) / "sim.log"
        command = [sys.executable, "-m", "hil.cli", "sim", "--transport", self.transport, "--seed", str(self.seed),
                   "--endpoints", str(endpoints), *self.extra_args]
        if self.geometry:
            command += ["--geometry", self.geometry]
        if self.truth:
            command += ["--truth", self.truth, "--force"]  # the caller's own output check has run
        with open(log, "wb") as stderr:
            # its own session: a signal to the controller's process group (timeout, a shell's Ctrl-C) reaches
            # the controller only, which stops the platform first and then this simulator
            self.process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            stderr=stderr, preexec_fn=_die_with_parent, start_new_session=True)
        deadline = time.monotonic() + self.startup_timeout_s
        while not endpoints.exists():
            if self.process.poll() is not None:
                text = log.read_text(errors="replace")[-2000:]
                raise SessionError(f"the simulator exited with code {self.process.returncode} before it was "
                                   f"ready:\n{text}")
            if time.monotonic() > deadline:
                self.stop()
                raise SessionError(f"the simulator did not come up within {self.startup_timeout_s} s")
            time.sleep(0.05)
        self.info = json.loads(endpoints.read_text())
        return Endpoints.from_json(self.info)

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 5 s; removes the temporary folder."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None
        if self._folder is not None:
            with contextlib.suppress(OSError):
                text = (Path(self._folder.name) / "sim.log").read_text(errors="replace")
                self.wire_lines = [line[len(WIRE_LINE):] for line in text.splitlines() if line.startswith(WIRE_LINE)]
            self._folder.cleanup()
            self._folder = None

    def __enter__(self) -> Endpoints:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
