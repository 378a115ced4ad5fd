"""The six emulated servo-valve drives: state machine, set-points, following-error monitor, heartbeat watchdog.

Device side of docs/can-protocol.md ("Drive", "Drive watchdog"). `Drives` owns no lock and no thread: `LegNodes`
calls it under its lock and flushes what it queued with `emit`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import canopen

from drivers.canopen import protocol as cp
from sim_backend.network import SimNetwork
from sim_backend.plant import Plant

logger = logging.getLogger(__name__)

Frame = tuple[int, bytes]

STALL_SPEED_MM_S = 0.5  # a leg slower than this is "not moving" for the following-error monitor
STALL_TIME_S = 0.1
IN_POSITION_MM = 0.05
_FOLLOWING, _WATCHDOG = int(cp.SW_FOLLOWING_ERROR), int(cp.SW_WATCHDOG)


@dataclass
class SimDrive:
    """One drive's state; `heartbeat_*` is its consumer entry 0x1016:1 and when the producer was last heard."""

    leg: int
    node: canopen.LocalNode
    status_id: int
    state: cp.DriveState = cp.DriveState.DISABLED
    control_word: int = 0
    setpoint_mm: float | None = None
    at_limit: bool = False
    following_error: bool = False
    stall_s: float = 0.0
    following_limit_mm: float = 5.0
    sent_key: int = -1  # state bits + following-error and watchdog bits last sent
    heartbeat_node: int = 0
    heartbeat_ms: int = 0  # 0: the watchdog is off
    heartbeat_seen_ns: int | None = None  # None: not armed (no heartbeat since configuring or tripping)
    watchdog: bool = False  # tripped since the last control word (status bit SW_WATCHDOG)


class Drives:
    """The drives of one plant; see the module docstring."""

    def __init__(self, plant: Plant, network: SimNetwork, emit: Callable[[Frame], None],
                 clock: Callable[[], int]) -> None:
        self.plant = plant
        self._network = network
        self._emit = emit
        self._clock = clock
        self.drives: list[SimDrive] = []
        self._consumed: set[int] = set()  # heartbeat COB-IDs subscribed for the watchdog

    def add(self, leg: int, node_id: int, node: canopen.LocalNode) -> SimDrive:
        """A drive for leg `leg` (0-based) on its canopen node."""
        drv = SimDrive(leg, node, cp.TPDO1_BASE + node_id)
        self.drives.append(drv)
        return drv

    def of_node(self, node: canopen.LocalNode) -> SimDrive | None:
        """The drive on this canopen node, if it is one."""
        return next((d for d in self.drives if d.node is node), None)

    @staticmethod
    def operational(drv: SimDrive) -> bool:
        """PDOs flow only in OPERATIONAL."""
        return bool(drv.node.nmt.state == "OPERATIONAL")

    # --- monitors ---------------------------------------------------------------------------------------

    def monitor(self, dt: float) -> None:
        """After the plant advanced `dt` s: following-error monitor, status on change."""
        for drv in self.drives:
            if drv.state in (cp.DriveState.ACTIVE, cp.DriveState.HOLD):
                i = drv.leg
                err = abs(self.plant.target[i] - self.plant.position[i])
                if err > drv.following_limit_mm and abs(self.plant.velocity[i]) < STALL_SPEED_MM_S:
                    drv.stall_s += dt
                    if drv.stall_s > STALL_TIME_S:
                        drv.following_error = True
                        self.fault(drv, cp.EMCY_FOLLOWING_ERROR, 0x21)
                else:
                    drv.stall_s = 0.0
            self.send_status_if_changed(drv)

    def check_watchdog(self, now_ns: int) -> None:
        """Heartbeat consumers: a drive whose producer is silent for its time goes from ACTIVE to HOLD."""
        for drv in self.drives:
            seen = drv.heartbeat_seen_ns
            if drv.heartbeat_ms and seen is not None and now_ns - seen > drv.heartbeat_ms * 1_000_000:
                drv.heartbeat_seen_ns = None  # one event per loss; re-armed by the next heartbeat
                drv.watchdog = True
                if drv.state == cp.DriveState.ACTIVE:
                    self.set_state(drv, cp.DriveState.HOLD)  # bumpless: holds the ACTUAL position
                logger.info("sim drive of leg %d: no heartbeat of node 0x%02X for %d ms, %s", drv.leg + 1,
                            drv.heartbeat_node, drv.heartbeat_ms, drv.state.name)
                self.send_status_if_changed(drv)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """A heartbeat of some producer: arm or feed the consumers that watch it."""
        now = self._clock()
        for drv in self.drives:
            if drv.heartbeat_ms and cp.HEARTBEAT_BASE + drv.heartbeat_node == can_id:
                drv.heartbeat_seen_ns = now

    def consume(self, drv: SimDrive, value: int) -> None:
        """SDO write of 0x1016:1: watch node (bits 16-23) with time ms (bits 0-15); armed by its next heartbeat."""
        drv.heartbeat_node, drv.heartbeat_ms = cp.decode_consumer_heartbeat(value)
        drv.heartbeat_seen_ns = None
        can_id = cp.HEARTBEAT_BASE + drv.heartbeat_node
        if drv.heartbeat_ms and can_id not in self._consumed:
            self._consumed.add(can_id)
            self._network.subscribe(can_id, self._on_heartbeat)

    # --- status -----------------------------------------------------------------------------------------

    def status_word(self, drv: SimDrive) -> int:
        """Status word 0x6041 now: state bits and flags."""
        i = drv.leg
        word = int(drv.state)
        if drv.at_limit or self.plant.position[i] in self.plant.stroke[i]:
            word |= cp.SW_AT_LIMIT
        if abs(self.plant.target[i] - self.plant.position[i]) < IN_POSITION_MM:
            word |= cp.SW_IN_POSITION
        if drv.following_error:
            word |= cp.SW_FOLLOWING_ERROR
        if drv.watchdog:
            word |= cp.SW_WATCHDOG
        return word

    def status_frame(self, drv: SimDrive) -> Frame:
        """The status TPDO1 now (and remember what it said)."""
        word = self.status_word(drv)
        drv.sent_key = word & (cp.SW_STATE_MASK | cp.SW_FOLLOWING_ERROR | cp.SW_WATCHDOG)
        return drv.status_id, cp.encode_drive_status(word, self.plant.encoder_reading(drv.leg))

    def send_status_if_changed(self, drv: SimDrive) -> None:
        """A status TPDO at once when state, following error or watchdog changed (in OPERATIONAL)."""
        key = drv.state | (_FOLLOWING if drv.following_error else 0) | (_WATCHDOG if drv.watchdog else 0)
        if key != drv.sent_key and drv.node.nmt.state == "OPERATIONAL":  # runs per drive on every plant step
            self._emit(self.status_frame(drv))

    # --- state machine ----------------------------------------------------------------------------------

    def set_state(self, drv: SimDrive, state: cp.DriveState) -> None:
        """Enter `state`; HOLD and ACTIVE start by holding the actual position."""
        i = drv.leg
        if state in (cp.DriveState.ACTIVE, cp.DriveState.HOLD):
            if drv.state != state:
                self.plant.target[i] = self.plant.position[i]  # bumpless: hold until told otherwise
                drv.setpoint_mm = None
            self.plant.servo_on[i] = True
        else:
            self.plant.servo_on[i] = False
        if state != cp.DriveState.FAULT:
            drv.following_error = False
        drv.stall_s = 0.0
        drv.state = state
        self.send_status_if_changed(drv)

    def fault(self, drv: SimDrive, code: int, register: int) -> None:
        """To FAULT with an EMCY (once)."""
        if drv.state == cp.DriveState.FAULT:
            return
        self.set_state(drv, cp.DriveState.FAULT)
        drv.node.emcy.send(code, register)
        logger.info("sim drive of leg %d: FAULT, EMCY 0x%04X", drv.leg + 1, code)

    def on_setpoint(self, drv: SimDrive, value: float) -> None:
        """RPDO1: followed at once in ACTIVE, remembered otherwise."""
        drv.setpoint_mm = value
        if drv.state == cp.DriveState.ACTIVE:
            self.plant.target[drv.leg], drv.at_limit = self.plant.clamp_to_stroke(drv.leg, value)

    def apply_control(self, drv: SimDrive, word: int) -> None:
        """RPDO2: the control word; any control word also clears the watchdog bit (the controller is back)."""
        rising_reset = word & cp.CW_RESET_FAULT and not drv.control_word & cp.CW_RESET_FAULT
        drv.control_word = word
        drv.watchdog = False
        if drv.state == cp.DriveState.FAULT:
            if rising_reset:
                drv.node.emcy.reset()
                self.set_state(drv, cp.DriveState.DISABLED)
            self.send_status_if_changed(drv)
            return
        if word & cp.CW_ENABLE and word & cp.CW_ACTIVE:
            self.set_state(drv, cp.DriveState.ACTIVE)
        elif word & cp.CW_ENABLE:
            self.set_state(drv, cp.DriveState.HOLD)
        else:
            self.set_state(drv, cp.DriveState.DISABLED)

    def reboot(self, drv: SimDrive) -> None:
        """NMT reset: DISABLED, and the communication objects back to their defaults (0x1016 off)."""
        drv.heartbeat_node, drv.heartbeat_ms, drv.heartbeat_seen_ns, drv.watchdog = 0, 0, None, False
        self.set_state(drv, cp.DriveState.DISABLED)
        drv.control_word = 0
