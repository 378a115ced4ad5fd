"""The six emulated CiA 408 hydraulic axis controllers, built from their device file and honouring it.

Device side of docs/can-protocol.md ("Bringing your own drives"). Each drive keeps the profile's device state
machine (drivers.canopen.cia408): INIT after boot; control words step it through DISABLED, HOLD and ACTIVE
(every state between on the way); a fault goes through FAULT_REACTION to FAULT_DISABLED (fail-safe: valve
closed, the axis hydraulically locked) with an EMCY and the error code in 0x604E; a reset is the fault's
pattern, then the same with R set. In HOLD it holds the hold set-point 0x6614:1; in ACTIVE it follows the
bus set-point only with device mode 0x6042 = 1 and control mode 0x6043 = 9 (axis position: what the plant
models), else it holds. Its PDOs are the ones its node holds at NMT start (the device file's, or what the
host wrote): RPDOs write their mapped objects (dummy entries skipped), the status TPDO goes out on every n-th
SYNC (types 1..240), on its event timer (254/255), or never (255 with event timer 0, the default of many
devices). The master's heartbeat (0x1016:1) stopping is a fault; time in which the simulator itself was held
up (its watchdog checks `SIM_HELD_UP_NS` or more apart: a host pause of both sides) is not silence, as a
drive's own clock would not have run either. `Drives` owns no lock and no thread:
`LegNodes` calls it under its lock and flushes what it queued with `emit`.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import canopen

from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.drive_layout import DriveCodec
from drivers.canopen.pdo_layout import (
    ASYNC_TYPES,
    SYNC_TYPES,
    DeviceFile,
    DeviceFileError,
    Tpdo,
    build_tpdo,
    variable,
)
from sim_backend.network import SimNetwork
from sim_backend.plant import Plant

logger = logging.getLogger(__name__)

Frame = tuple[int, bytes]
State = c408.DeviceState

STALL_SPEED_MM_S = 0.5  # a leg slower than this is "not moving" for the following-error monitor
STALL_TIME_S = 0.1
FOLLOWING_LIMIT_MM = 5.0
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard or heartbeat error
EMCY_PDO_LENGTH = 0x8210  # CiA 301: PDO not processed due to length error
SERVO_ON = (State.HOLD, State.ACTIVE, State.FAULT_HOLD)


@dataclass
class RxPdo:
    """One RPDO as the node holds it: struct and the (index, subindex) of each value."""

    frame: struct.Struct
    objects: tuple[tuple[int, int], ...]


@dataclass
class SimDrive:
    """One drive: node, own device file, codec (scale, offset, set-point object), state and watchdog."""

    leg: int
    node: canopen.LocalNode
    device: DeviceFile
    codec: DriveCodec
    state: State = State.INIT
    control_word: int = 0
    setpoint_counts: int | None = None
    at_limit: bool = False
    following_error: bool = False
    stall_s: float = 0.0
    error_code: int = 0
    heartbeat_node: int = 0
    heartbeat_ms: int = 0
    heartbeat_seen_ns: int | None = None  # None: not armed
    rx: dict[int, RxPdo] = field(default_factory=dict)
    tpdo: Tpdo | None = None
    tx_frame: struct.Struct | None = None
    next_tx_ns: int = 0

    def value(self, index: int, subindex: int = 0) -> int:
        """An object's value as the node holds it now (signed where its type is)."""
        return int(variable(self.node.object_dictionary, index, subindex).decode_raw(self.node.get_data(index, subindex)))

    @property
    def follows_bus(self) -> bool:
        """Device mode 1 (set-point via the bus) and control mode 9 (axis position)."""
        return (self.value(c408.OD_DEVICE_MODE) == c408.DEVICE_MODE_BUS
                and self.value(c408.OD_CONTROL_MODE) == c408.CONTROL_MODE_AXIS_POSITION)


SIM_HELD_UP_NS = 50_000_000  # watchdog checks this far apart (ten 5 ms ticks): the simulator was held up


class Drives:
    """The drives of one plant; see the module docstring."""

    def __init__(self, plant: Plant, network: SimNetwork, emit: Callable[[Frame], None],
                 clock: Callable[[], int]) -> None:
        self.plant = plant
        self._network = network
        self._emit = emit
        self._clock = clock
        self.drives: list[SimDrive] = []
        self._consumed: set[int] = set()
        self.hearing: set[int] | None = None  # legs whose drives hear the frames being delivered (None: all)
        self._checked_ns: int | None = None  # the last watchdog check

    def add(self, drv: SimDrive) -> SimDrive:
        """Take a drive (leg 0-based) and its PDOs from its node."""
        self.drives.append(drv)
        self.configure(drv)
        return drv

    def of_node(self, node: canopen.LocalNode) -> SimDrive | None:
        """The drive on this canopen node, if it is one."""
        return next((d for d in self.drives if d.node is node), None)

    # --- PDOs as the node holds them ------------------------------------------------------------------

    def _pdo(self, drv: SimDrive, comm: int, mapping: int, number: int) -> Tpdo:
        count = drv.value(mapping, 0)
        entries = tuple(drv.value(mapping, k) & 0xFFFFFFFF for k in range(1, count + 1))
        ttype = drv.value(comm, 2) if drv.device.value(comm, 2) is not None else 255
        timer = drv.value(comm, 5) if drv.device.value(comm, 5) is not None else 0
        return build_tpdo(drv.device.od, drv.device.path, number, drv.value(comm, 1), ttype, timer, entries)

    def configure(self, drv: SimDrive) -> None:
        """The RPDOs and the first TPDO as the node's objects say now (at NMT start); unusable ones are left out."""
        drv.rx = {}
        for rpdo in drv.device.rpdos:
            n = rpdo.number - 1
            try:
                pdo = self._pdo(drv, 0x1400 + n, 0x1600 + n, rpdo.number)
            except (DeviceFileError, KeyError, canopen.sdo.SdoAbortedError):
                continue
            drv.rx[pdo.cob_id] = RxPdo(struct.Struct(pdo.struct_format()),
                                       tuple((o.index, o.subindex) for o in pdo.values()))
        drv.tpdo, drv.tx_frame = None, None
        if drv.device.tpdos:
            n = drv.device.tpdos[0].number - 1
            try:
                drv.tpdo = self._pdo(drv, 0x1800 + n, 0x1A00 + n, n + 1)
                drv.tx_frame = struct.Struct(drv.tpdo.struct_format())
            except (DeviceFileError, KeyError, canopen.sdo.SdoAbortedError):
                drv.tpdo = None
        drv.next_tx_ns = self._clock()

    def status_frame(self, drv: SimDrive) -> Frame | None:
        """The status TPDO now (None without one)."""
        if drv.tpdo is None or drv.tx_frame is None:
            return None
        values = [self.live(drv, o.index, o.subindex) for o in drv.tpdo.values()]
        return drv.tpdo.cob_id, drv.tx_frame.pack(*values)

    def on_sync(self, drv: SimDrive, count: int) -> Frame | None:
        """The status TPDO on the `count`-th SYNC, if its transmission type says so (OPERATIONAL only)."""
        tpdo = drv.tpdo
        if tpdo is None or tpdo.transmission_type not in SYNC_TYPES or drv.node.nmt.state != "OPERATIONAL":
            return None
        return self.status_frame(drv) if count % tpdo.transmission_type == 0 else None

    def on_timer(self, now_ns: int) -> list[Frame]:
        """Status TPDOs of asynchronous drives whose event timer ran out."""
        out = []
        for drv in self.drives:
            tpdo = drv.tpdo
            if tpdo is None or tpdo.transmission_type not in ASYNC_TYPES or not tpdo.event_timer_ms:
                continue
            if now_ns >= drv.next_tx_ns and drv.node.nmt.state == "OPERATIONAL":
                drv.next_tx_ns = max(drv.next_tx_ns + tpdo.event_timer_ms * 1_000_000, now_ns)
                frame = self.status_frame(drv)
                if frame is not None:
                    out.append(frame)
        return out

    def on_rpdo(self, drv: SimDrive, can_id: int, data: bytes | bytearray) -> None:
        """An RPDO: its values into the mapped objects, the set-point before the control word."""
        rx = drv.rx.get(can_id)
        if rx is None:
            return
        if len(data) != rx.frame.size:
            drv.node.emcy.send(EMCY_PDO_LENGTH, 0x11)
            return
        control = None
        for obj, value in zip(rx.objects, rx.frame.unpack(data), strict=True):
            if obj == (c408.OD_CONTROL_WORD, 0):
                control = value
            elif obj == drv.codec.setpoint_object:
                self.on_setpoint(drv, value)
            else:
                var = variable(drv.node.object_dictionary, *obj)
                drv.node.data_store.setdefault(obj[0], {})[obj[1]] = var.encode_raw(value)
        if control is not None:
            self.apply_control(drv, control)

    # --- values -----------------------------------------------------------------------------------------

    def live(self, drv: SimDrive, index: int, subindex: int) -> int:
        """The value of an object now: the live ones computed, the others as stored."""
        if index == c408.OD_STATUS_WORD:
            return self.status_word(drv)
        if (index, subindex) == drv.codec.actual_object:
            return drv.codec.counts(self.plant.encoder_reading(drv.leg))
        if index == c408.OD_ERROR_CODE:
            return drv.error_code
        if index == c408.OD_CONTROL_WORD:
            return drv.control_word
        return drv.value(index, subindex)

    def status_word(self, drv: SimDrive) -> int:
        """Status word 0x6041 now: the state's pattern, limit touched, control deviation."""
        word = int(drv.state)
        i = drv.leg
        if drv.at_limit or self.plant.position[i] in self.plant.stroke[i]:
            word |= c408.SW_LIMIT
        if drv.following_error:
            word |= c408.SW_DEVIATION
        return word

    # --- monitors ---------------------------------------------------------------------------------------

    def monitor(self, dt: float) -> None:
        """After the plant advanced `dt` s: a fault reaction ends, the following-error monitor."""
        for drv in self.drives:
            if drv.state == State.FAULT_REACTION:
                self._enter(drv, State.FAULT_DISABLED)
            elif drv.state in (State.ACTIVE, State.HOLD):
                i = drv.leg
                err = abs(self.plant.target[i] - self.plant.position[i])
                if err > FOLLOWING_LIMIT_MM and abs(self.plant.velocity[i]) < STALL_SPEED_MM_S:
                    drv.stall_s += dt
                    if drv.stall_s > STALL_TIME_S:
                        drv.following_error = True
                        self.fault(drv, cp.EMCY_FOLLOWING_ERROR, 0x21)
                else:
                    drv.stall_s = 0.0

    def check_watchdog(self, now_ns: int) -> None:
        """Heartbeat consumers: a drive whose producer is silent for its time faults (fail-safe); a gap since
        the last check of `SIM_HELD_UP_NS` or more was the simulator's own pause and does not count."""
        held_up = 0 if self._checked_ns is None else now_ns - self._checked_ns
        self._checked_ns = now_ns
        for drv in self.drives:
            if held_up >= SIM_HELD_UP_NS and drv.heartbeat_seen_ns is not None:
                drv.heartbeat_seen_ns = min(drv.heartbeat_seen_ns + held_up, now_ns)
            seen = drv.heartbeat_seen_ns
            if drv.heartbeat_ms and seen is not None and now_ns - seen > drv.heartbeat_ms * 1_000_000:
                drv.heartbeat_seen_ns = None  # one event per loss; re-armed by the next heartbeat
                logger.info("sim drive of leg %d: no heartbeat of node 0x%02X for %d ms", drv.leg + 1,
                            drv.heartbeat_node, drv.heartbeat_ms)
                self.fault(drv, EMCY_HEARTBEAT, 0x11)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now, hearing = self._clock(), self.hearing
        for drv in self.drives:
            if hearing is not None and drv.leg not in hearing:
                continue  # on another bus
            if drv.heartbeat_ms and cp.HEARTBEAT_BASE + drv.heartbeat_node == can_id:
                drv.heartbeat_seen_ns = now

    def consume(self, drv: SimDrive, value: int) -> None:
        """0x1016:1 written: watch node (bits 16-23) with time ms (bits 0-15); armed by its next heartbeat."""
        drv.heartbeat_node, drv.heartbeat_ms = cp.decode_consumer_heartbeat(value)
        drv.heartbeat_seen_ns = None
        can_id = cp.HEARTBEAT_BASE + drv.heartbeat_node
        if drv.heartbeat_ms and can_id not in self._consumed:
            self._consumed.add(can_id)
            self._network.subscribe(can_id, self._on_heartbeat)

    # --- state machine ----------------------------------------------------------------------------------

    def _hold_reading(self, drv: SimDrive) -> float:
        return drv.codec.reading_mm(self._clamped(drv, drv.value(c408.OD_AXIS_HOLD, 1)))

    def _clamped(self, drv: SimDrive, counts: int) -> int:
        upper, lower = drv.value(c408.OD_AXIS_UPPER_LIMIT, 1), drv.value(c408.OD_AXIS_LOWER_LIMIT, 1)
        drv.at_limit = not lower <= counts <= upper
        return min(max(counts, lower), upper)

    def _target(self, drv: SimDrive) -> None:
        """Where the axis goes in its state: the bus set-point in ACTIVE (when it follows the bus), else the
        hold set-point; nowhere (valve closed) outside HOLD, ACTIVE and FAULT_HOLD."""
        i = drv.leg
        self.plant.servo_on[i] = drv.state in SERVO_ON
        if not self.plant.servo_on[i]:
            return
        if drv.state == State.ACTIVE and drv.follows_bus and drv.setpoint_counts is not None:
            reading = drv.codec.reading_mm(self._clamped(drv, drv.setpoint_counts))
        else:
            reading = self._hold_reading(drv)
        self.plant.target[i], clamped = self.plant.clamp_to_stroke(i, reading)
        drv.at_limit = drv.at_limit or clamped

    def _enter(self, drv: SimDrive, state: State) -> None:
        if drv.state != state:
            logger.debug("sim drive of leg %d: %s -> %s", drv.leg + 1, drv.state.name, state.name)
        drv.state = state
        if not state.fault:
            drv.following_error = False
        drv.stall_s = 0.0
        self._target(drv)

    def fault(self, drv: SimDrive, code: int, register: int) -> None:
        """The fault reaction (once): FAULT_REACTION, then FAULT_DISABLED; EMCY and 0x604E say why."""
        if drv.state.fault:
            return
        drv.error_code = code
        self._enter(drv, State.FAULT_REACTION)
        drv.node.emcy.send(code, register)
        logger.info("sim drive of leg %d: fault 0x%04X", drv.leg + 1, code)

    def on_setpoint(self, drv: SimDrive, counts: int) -> None:
        """The bus set-point (0x6600:1 or the rig's object): followed in ACTIVE, remembered otherwise."""
        drv.setpoint_counts = counts
        if drv.state == State.ACTIVE:
            self._target(drv)

    def on_hold_setpoint(self) -> None:
        """0x6614:1 changed: drives in HOLD go to it."""
        for drv in self.drives:
            if drv.state in (State.HOLD, State.FAULT_HOLD):
                self._target(drv)

    def apply_control(self, drv: SimDrive, word: int) -> None:
        """A control word: a reset on R's rising edge in a fault state, else every step towards the request."""
        rising = word & c408.CW_R and not drv.control_word & c408.CW_R
        drv.control_word = word
        if drv.state.fault:
            if drv.state in c408.RESET_TO and rising:
                drv.error_code = 0
                drv.node.emcy.reset()
                self._enter(drv, c408.RESET_TO[drv.state])
            elif drv.state == State.FAULT_HOLD and not word & c408.CW_H:
                self._enter(drv, State.FAULT_DISABLED)
            if drv.state.fault:
                return
        current = State.INIT if drv.state == State.NOT_READY else drv.state
        for step in c408.steps(current, c408.requested_state(word)):
            self._enter(drv, step)

    def make_safe(self, drv: SimDrive) -> None:
        """PDOs stopped (NMT stop or pre-operational) in ACTIVE: the communication-error reaction, to HOLD."""
        if drv.state == State.ACTIVE:
            self._enter(drv, State.HOLD)

    def reboot(self, drv: SimDrive) -> None:
        """NMT reset: INIT, communication and application objects back to the file's defaults."""
        drv.heartbeat_node, drv.heartbeat_ms, drv.heartbeat_seen_ns = 0, 0, None
        drv.control_word, drv.setpoint_counts, drv.error_code, drv.at_limit = 0, None, 0, False
        drv.node.data_store.clear()
        self._enter(drv, State.INIT)
        self.configure(drv)
