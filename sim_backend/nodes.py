"""Emulation of the six encoders and six drives: the device side of docs/can-protocol.md.

Each node is a canopen `LocalNode` built from the shipped EDS (drivers/canopen/eds/), so NMT (state machine, boot-up,
heartbeat producer with 0x1017) and the SDO server are canopen's own, on a `SimNetwork` (the project's one
network shim). The cyclic traffic (SYNC -> encoder TPDOs, set-point and control-word RPDOs, drive status
TPDOs) is subscribed on the same network and handled by `SimEncoder` and `Drives` (sim_backend.drives: CiA 408,
from the drive's own device file), answering a SYNC with one batch of frames.

`LegNodes.deliver(frames)` takes frames from the bus hub; everything the nodes send goes to `send(frames)`. A rig
of several buses: `deliver(frames, bus)` says which bus they came from, and only the nodes on it hear them (a
SYNC, an NMT command to all, the controller's heartbeat); the caller routes what they send by CAN id
(`drivers.canopen.rig.frame_routes`).
`tick()` (called every few ms by the simulator's timer) advances the plant, runs the drives' following-error
monitor and heartbeat watchdog, and sends due heartbeats. Thread safe: one lock around node state and plant.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import canopen

from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import SIGNED_TYPES, UNSIGNED_TYPES, DeviceFile, load_device, variable
from drivers.canopen.rig import Rig, default_rig
from sim_backend.drives import Drives, SimDrive
from sim_backend.encoders import SimEncoder
from sim_backend.network import SimNetwork
from sim_backend.plant import Plant

Frame = tuple[int, bytes]
SendFn = Callable[[list[Frame]], None]


class LegNodes:
    """Six encoder and six drive nodes on one plant; see the module docstring."""

    def __init__(self, plant: Plant, send: SendFn, clock: Callable[[], int] = time.monotonic_ns,
                 rig: Rig | None = None) -> None:
        self.rig = rig or default_rig()
        self.plant = plant
        self._send = send
        self._clock = clock
        self.lock = threading.RLock()
        self._outbox: list[Frame] = []
        self.network = SimNetwork(lambda i, d: self._outbox.append((i, d)), clock)
        self.drive_logic = Drives(plant, self.network, self._outbox.append, clock)
        self.sync_count = 0  # SYNCs of the first bus
        self._syncs: dict[str | None, int] = {}  # per bus heard (None: all)
        self._hearing: str | None = None  # the bus of the frames being delivered (None: every node hears them)
        self._leg_bus = [n.bus for n in self.rig.encoders], [n.bus for n in self.rig.drives]
        self._bus_ids = {b.name: [n.node_id for n in self.rig.bus_nodes(b.name)] for b in self.rig.buses}
        self._drive_legs = {b.name: {n.leg - 1 for n in self.rig.drives if n.bus == b.name} for b in self.rig.buses}
        self.frames_in = 0
        self.frames_out = 0
        self.silent_heartbeats: set[int] = set()
        self.encoders: list[SimEncoder] = []
        self.drives: list[SimDrive] = self.drive_logic.drives
        self.nodes: dict[int, canopen.LocalNode] = {}
        self.network.subscribe(cp.SYNC_ID, self._on_sync)
        self._drive_of: dict[int, SimDrive] = {}  # RPDO COB-IDs -> drive
        self._encoder_at: dict[int, SimEncoder] = {}  # node id -> encoder
        self._drive_at: dict[int, SimDrive] = {}  # node id -> drive
        self._fixed: dict[int, set[int]] = {}  # node id -> PDO objects its device file marks read-only
        for leg in range(cp.LEGS):
            enc_spec, drv_spec = self.rig.encoders[leg], self.rig.drives[leg]
            enc_id, drv_id = enc_spec.node_id, drv_spec.node_id
            device = load_device(enc_spec.device.path, enc_id)  # the sim's own object dictionary
            assert enc_spec.codec is not None and drv_spec.drive is not None
            enc = SimEncoder(leg, self._make_node(enc_id, device.od), device, enc_spec.codec)
            self.encoders.append(enc)
            self._encoder_at[enc_id] = enc
            drive_file = load_device(drv_spec.device.path, drv_id)
            self._fixed[drv_id] = _open_fixed_mappings(drive_file)
            drv = SimDrive(leg, self._make_node(drv_id, drive_file.od), drive_file, drv_spec.drive)
            self.drive_logic.add(drv)
            self._drive_at[drv_id] = drv
            for rpdo in drive_file.rpdos:
                self._drive_of[rpdo.cob_id] = drv
                self.network.subscribe(rpdo.cob_id, self._on_rpdo)
        self.network.subscribe(cp.NMT_ID, self._after_nmt)

    def _make_node(self, node_id: int, od: Any) -> canopen.LocalNode:
        node = canopen.LocalNode(node_id, od)
        node.associate_network(self.network)  # type: ignore[arg-type]

        def read(index: int, subindex: int, od: object) -> int | None:
            return self._sdo_read(node_id, index, subindex)

        def write(index: int, subindex: int, od: object, data: bytes) -> None:
            self._sdo_write(node_id, index, subindex, data)

        node.add_read_callback(read)
        node.add_write_callback(write)
        self.nodes[node_id] = node
        return node

    # --- entry points -----------------------------------------------------------------------------------

    def boot(self) -> None:
        """Power-on: every node sends its boot-up message and enters PRE-OPERATIONAL with heartbeats."""
        with self.lock:
            for node in self.nodes.values():
                self._reboot(node)
            self._flush()

    def deliver(self, frames: list[Frame], bus: str | None = None) -> None:
        """Frames from the bus (other stations; `bus`: the one they came from, heard by its nodes only); answers
        go to `send`."""
        with self.lock:
            stamp = time.time()
            hearing = self._hearing = bus if len(self.rig.buses) > 1 else None
            self.drive_logic.hearing = None if hearing is None else self._drive_legs[hearing]
            try:
                for can_id, data in frames:
                    self.frames_in += 1
                    if hearing is not None and can_id == cp.NMT_ID and len(data) == 2 and data[1] == 0:
                        for node_id in self._bus_ids[hearing]:  # "all nodes": all nodes of this bus
                            self.network.notify(can_id, bytes([data[0], node_id]), stamp)
                    else:
                        self.network.notify(can_id, data, stamp)
            finally:
                self._hearing = self.drive_logic.hearing = None
            self._flush()

    def tick(self) -> None:
        """Advance the plant, run the drive monitors and watchdogs, send due heartbeats."""
        with self.lock:
            now = self._clock()
            self._advance(now)
            self.drive_logic.check_watchdog(now)
            self._outbox.extend(self.drive_logic.on_timer(now))
            for task in self.network.due(now):
                if task.can_id - cp.HEARTBEAT_BASE not in self.silent_heartbeats:
                    self._outbox.append((task.can_id, task.data))
            self._flush()

    @property
    def async_period_s(self) -> float | None:
        """The shortest event timer of the asynchronous encoders (s), None if all send on SYNC."""
        periods = [enc.period_ns for enc in self.encoders if enc.asynchronous]
        return min(periods) / 1e9 if periods else None

    def emit_async(self) -> None:
        """The TPDOs of asynchronous encoders whose event timer ran out (called by the simulator's timer)."""
        with self.lock:
            now = self._clock()
            frames: list[Frame] = []
            for enc in self.encoders:
                if enc.asynchronous and now >= enc.next_ns:
                    if not frames:
                        self._advance(now)
                    frame = enc.on_timer(self.plant, now)
                    if frame is not None:
                        frames.append(frame)
            self._outbox.extend(frames)
            self._flush()

    def _flush(self) -> None:
        if self._outbox:
            frames = list(self._outbox)
            self._outbox.clear()  # the same list object: Drives appends to it too
            self.frames_out += len(frames)
            self._send(frames)

    # --- cyclic traffic ---------------------------------------------------------------------------------

    def _advance(self, now: int) -> None:
        dt = self.plant.advance(now)
        if dt > 0:
            self.drive_logic.monitor(dt)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._advance(self._clock())
        hearing = self._hearing
        count = self._syncs[hearing] = self._syncs.get(hearing, 0) + 1
        if hearing is None or hearing == self.rig.buses[0].name:
            self.sync_count += 1
        out = self._outbox
        encoder_bus, drive_bus = self._leg_bus
        for enc in self.encoders:
            if hearing is None or encoder_bus[enc.leg] == hearing:
                frame = enc.on_sync(self.plant)
                if frame is not None:
                    out.append(frame)
        for drv in self.drives:
            if hearing is None or drive_bus[drv.leg] == hearing:
                frame = self.drive_logic.on_sync(drv, count)
                if frame is not None:
                    out.append(frame)

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        drv = self._drive_of[can_id]
        if drv.node.nmt.state != "OPERATIONAL":  # six per cycle: the check inline
            return
        self._advance(self._clock())
        self.drive_logic.on_rpdo(drv, can_id, data)

    # --- NMT and SDO --------------------------------------------------------------------------------------

    def _reboot(self, node: canopen.LocalNode) -> None:
        node.nmt.send_command(cp.NMTCommand.RESET_NODE)  # state INITIALISING: boot-up message
        node.nmt.send_command(cp.NMTCommand.PRE_OPERATIONAL)  # heartbeat producer starts (0x1017)
        drv = self.drive_logic.of_node(node)
        if drv is not None:
            self.drive_logic.reboot(drv)
        for enc in self.encoders:
            if enc.node is node:
                enc.reboot()

    def _after_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """canopen's NmtSlave already changed the state; complete resets and make drives safe."""
        if len(data) != 2:
            return
        command, target = data[0], data[1]
        for node_id, node in self.nodes.items():
            if target not in (0, node_id):
                continue
            if command in (cp.NMTCommand.RESET_NODE, cp.NMTCommand.RESET_COMMUNICATION):
                self._reboot(node)
            elif command == cp.NMTCommand.START and node_id in self._encoder_at:
                self._encoder_at[node_id].configure()  # the TPDO as the host left it over SDO
            elif command == cp.NMTCommand.START and node_id in self._drive_at:
                self.drive_logic.configure(self._drive_at[node_id])  # the PDOs as the host left them
            elif node.nmt.state != "OPERATIONAL" and node_id in self._drive_at:
                self.drive_logic.make_safe(self._drive_at[node_id])  # PDOs stopped

    def _sdo_read(self, node_id: int, index: int, subindex: int) -> int | None:
        """Live values for SDO uploads (canopen read callback); None means "use the stored value"."""
        enc = self._encoder_at.get(node_id)
        if enc is not None and (index, subindex) == enc.position_object:
            return enc.counts(self.plant)
        drv = self._drive_at.get(node_id)
        if drv is not None:
            if index == cp.OD_CONSUMER_HEARTBEAT and subindex == 1:
                return (drv.heartbeat_node << 16) | drv.heartbeat_ms
            if index in (c408.OD_STATUS_WORD, c408.OD_ERROR_CODE, c408.OD_CONTROL_WORD) or \
                    (index, subindex) == drv.codec.actual_object:
                return self.drive_logic.live(drv, index, subindex)
            if (index, subindex) == drv.codec.setpoint_object and drv.setpoint_counts is not None:
                return drv.setpoint_counts
        return None

    def _sdo_write(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """Apply SDO downloads that change behaviour (canopen write callback); abort what the file forbids."""
        drv = self._drive_at.get(node_id)
        if drv is None:
            return
        if index in self._fixed[node_id]:
            raise canopen.sdo.SdoAbortedError(c408.ABORT_FIXED_MAPPING)
        var = variable(drv.node.object_dictionary, index, subindex)
        value = int(var.decode_raw(bytes(data))) if var.data_type in SIGNED_TYPES | UNSIGNED_TYPES else None
        if value is not None and var.max is not None and value > var.max:
            raise canopen.sdo.SdoAbortedError(0x06090031)
        if value is not None and var.min is not None and value < var.min:
            raise canopen.sdo.SdoAbortedError(0x06090032)
        if index == cp.OD_CONSUMER_HEARTBEAT and subindex == 1 and value is not None:
            self.drive_logic.consume(drv, value)
        elif index == c408.OD_CONTROL_WORD and value is not None:
            self.drive_logic.apply_control(drv, value)
        elif (index, subindex) == drv.codec.setpoint_object and value is not None:
            self.drive_logic.on_setpoint(drv, value)
        elif index in (c408.OD_AXIS_HOLD, c408.OD_AXIS_UPPER_LIMIT, c408.OD_AXIS_LOWER_LIMIT) and subindex == 1:
            drv.node.data_store.setdefault(index, {})[subindex] = bytes(data)  # stored before it is acted on
            self.drive_logic.on_hold_setpoint()

    # --- fault injection ----------------------------------------------------------------------------------

    def set_encoder_fault(self, leg: int, *, dropped: bool | None = None, frozen: bool | None = None,
                          alarm: bool | None = None) -> None:
        """Drop (no TPDO), freeze (repeat the last TPDO) or alarm (alarm bit + EMCY 0x7305) encoder `leg` (0-based)."""
        with self.lock:
            enc = self.encoders[leg]
            if dropped is not None:
                enc.dropped = dropped
            if frozen is not None:
                enc.frozen = frozen
            if alarm is not None and alarm != enc.alarm:
                enc.alarm = alarm
                if alarm:
                    enc.node.emcy.send(cp.EMCY_POSITION_SENSOR, 0x81)
                else:
                    enc.node.emcy.reset()
            self._flush()

    def set_heartbeat_silent(self, node_id: int, silent: bool = True) -> None:
        """Stop (or resume) the heartbeat of one node."""
        with self.lock:
            if silent:
                self.silent_heartbeats.add(node_id)
            else:
                self.silent_heartbeats.discard(node_id)

    def send_emcy(self, node_id: int, code: int, register: int = 0x01, data: bytes = b"",
                  fault: bool = True) -> None:
        """Make a node send an EMCY; a drive with `fault` also enters FAULT."""
        with self.lock:
            node = self.nodes[node_id]
            drv = self.drive_logic.of_node(node)
            if drv is not None and fault and code != cp.EMCY_RESET:
                self.drive_logic.fault(drv, code, register)  # sends the EMCY
            else:
                node.emcy.send(code, register, data)
            self._flush()

    def set_leg_stuck(self, leg: int, stuck: bool = True) -> None:
        """Make leg `leg` (0-based) stick (it stops moving; its drive detects a following error)."""
        with self.lock:
            self._advance(self._clock())
            self.plant.stuck[leg] = stuck


def _open_fixed_mappings(device: DeviceFile) -> set[int]:
    """The PDO mapping objects the file marks read-only (fixed by the vendor), made writable in the sim's own
    object dictionary so that a write reaches the device and gets the vendor's answer, 0x06040047."""
    fixed = set()
    for base in (0x1600, 0x1A00):
        for pdo in device.rpdos if base == 0x1600 else device.tpdos:
            index = base + pdo.number - 1
            entry = device.od[index]
            subs = list(entry.values()) if hasattr(entry, "values") else [entry]
            if not any(var.writable for var in subs):
                fixed.add(index)
                for var in subs:
                    var.access_type = "rw"
    return fixed
