"""The outside rig assembled: the plant, twelve CANopen devices on one python-can bus, the I++ server.

The rig file is read here with tomllib (its format is the project's: docs/can-protocol.md, "Bringing your own
devices"): the encoder and drive device files, relative to the rig file, and each leg's node ids.
"""

from __future__ import annotations

import sys
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen

from kinematics import Geometry
from tests.outside_rig.device import Device
from tests.outside_rig.drive import AxisDrive
from tests.outside_rig.ipp_server import IppServer
from tests.outside_rig.plant import Plant
from tests.outside_rig.sensor import RotaryEncoder
from tests.outside_rig.truth import CMM_FRAME

SYNC_ID = 0x080
TICK_S = 0.01  # the heartbeat watch; shorter while a TPDO runs on an event timer


@dataclass(frozen=True)
class RigLayout:
    """What the rig file says: the two device files and each leg's (encoder node, drive node)."""

    encoder_eds: Path
    drive_eds: Path
    legs: tuple[tuple[int, int], ...]


def read_rig_file(path: Path) -> RigLayout:
    """The device files and node ids of a rig file; ValueError naming what is missing."""
    rig: dict[str, Any] = tomllib.loads(path.read_text(encoding="utf-8"))["rig"]
    try:
        encoder, drive = rig["encoder"]["device"], rig["drive"]["device"]
        legs = tuple((int(leg["encoder_node"]), int(leg["drive_node"])) for leg in rig["leg"])
    except KeyError as exc:
        raise ValueError(f"{path}: the outside rig needs rig.encoder.device, rig.drive.device and six "
                         f"[[rig.leg]] with encoder_node and drive_node ({exc} missing)") from None
    if len(legs) != 6:
        raise ValueError(f"{path}: six [[rig.leg]] tables, not {len(legs)}")
    return RigLayout(path.parent / encoder, path.parent / drive, legs)


class OutsideRig:
    """The plant on `truth`, its devices on `bus` (the caller's), the CMM on an I++ server; start(), stop()."""

    def __init__(self, bus: can.BusABC, layout: RigLayout, truth: Geometry, seed: int, cmm_host: str = "127.0.0.1",
                 cmm_port: int = 0, cmm_noise_mm: float = 0.003) -> None:
        self.plant = Plant(truth, CMM_FRAME)
        self.network = canopen.Network(bus)
        self.encoders = [RotaryEncoder(self.network, e, layout.encoder_eds, self.plant, leg)
                         for leg, (e, _) in enumerate(layout.legs)]
        self.drives = [AxisDrive(self.network, d, layout.drive_eds, self.plant, leg)
                       for leg, (_, d) in enumerate(layout.legs)]
        self.devices: list[Device] = [*self.encoders, *self.drives]
        self.network.subscribe(SYNC_ID, self._on_sync)
        self.cmm = IppServer(self.plant.balls_cmm, cmm_host, cmm_port, noise_mm=cmm_noise_mm, seed=seed)
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="outside-rig-ticker", daemon=True)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for device in self.devices:
            device.on_sync()

    def _tick(self) -> None:
        period = TICK_S
        while not self._stop.wait(period):
            now = time.monotonic()
            for device in self.devices:
                device.tick(now)
            period = min(device.next_tick_s() for device in self.devices)

    def start(self) -> OutsideRig:
        """Receive, boot every node (boot-up message, PRE-OPERATIONAL), serve the CMM."""
        sys.setswitchinterval(0.0005)  # a frame's thread gets the interpreter soon (default 5 ms)
        self.network.connect()  # the bus is ours already: this starts canopen's notifier on it
        self.plant.balls_cmm()  # compiles (or loads) the forward kinematics before a client waits on them
        for device in self.devices:
            device.boot()
        self._ticker.start()
        self.cmm.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._ticker.join(timeout=2.0)
        self.cmm.stop()
        for device in self.devices:
            device.node.nmt.stop_heartbeat()
        if self.network.notifier is not None:
            self.network.notifier.stop(2.0)
