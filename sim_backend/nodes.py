"""Emulation of the six encoders and six drives: the device side of docs/can-protocol.md.

Each node is a canopen `LocalNode` built from the shipped EDS (drivers/eds/), so NMT (state machine,
boot-up, heartbeat producer with 0x1017) and the SDO server are canopen's own. The cyclic traffic
(SYNC -> encoder TPDOs, set-point and control-word RPDOs, drive status TPDOs) is handled here with the
codecs of `drivers.can_protocol`, answering a SYNC with one batch of frames.

`LegNodes.deliver(frames)` takes frames from the bus hub; everything the nodes send goes to `send(frames)`.
`tick()` (called every few ms by the simulator's timer) advances the plant, runs the drives' following-error
monitor and sends due heartbeats. Thread safe: one lock around all node state and the plant.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import canopen

from drivers import can_protocol as cp
from sim_backend.plant import Plant

logger = logging.getLogger(__name__)

Frame = tuple[int, bytes]
SendFn = Callable[[list[Frame]], None]

STALL_SPEED_MM_S = 0.5  # a leg slower than this is "not moving" for the following-error monitor
STALL_TIME_S = 0.1
IN_POSITION_MM = 0.05


class PeriodicTask:
    """A frame the node set sends every `period_s` (canopen's send_periodic, driven by `LegNodes.tick`)."""

    def __init__(self, owner: SimNetwork, can_id: int, data: bytes, period_s: float, now_ns: int) -> None:
        self.owner = owner
        self.can_id = can_id
        self.data = bytes(data)
        self.period_ns = max(1, int(period_s * 1e9))
        self.due_ns = now_ns + self.period_ns

    def update(self, data: bytes | list[int]) -> None:
        """New payload from the next period on."""
        self.data = bytes(data)

    def stop(self) -> None:
        """Stop sending."""
        if self in self.owner.periodic:
            self.owner.periodic.remove(self)


class SimNetwork:
    """The network object canopen's LocalNodes talk to: routes frames by id, queues what they send."""

    def __init__(self, queue: Callable[[int, bytes], None], clock: Callable[[], int]) -> None:
        self.subscribers: dict[int, list[Callable[[int, bytearray, float], None]]] = {}
        self.periodic: list[PeriodicTask] = []
        self._queue = queue
        self._clock = clock

    def subscribe(self, can_id: int, callback: Callable[[int, bytearray, float], None]) -> None:
        """Route frames with `can_id` to `callback`."""
        self.subscribers.setdefault(can_id, []).append(callback)

    def unsubscribe(self, can_id: int, callback: Callable[[int, bytearray, float], None] | None = None) -> None:
        """Stop routing `can_id` (to `callback`, or to anyone)."""
        if callback is None:
            self.subscribers.pop(can_id, None)
        elif callback in self.subscribers.get(can_id, []):
            self.subscribers[can_id].remove(callback)

    def notify(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """Deliver one frame to its subscribers; their errors are logged, never raised."""
        for callback in self.subscribers.get(can_id, ()):
            try:
                callback(can_id, bytearray(data), timestamp)
            except Exception:
                logger.exception("sim node callback for 0x%03X failed", can_id)

    def send_message(self, can_id: int, data: bytes | bytearray | list[int], remote: bool = False) -> None:
        """Queue a frame for the bus."""
        self._queue(can_id, bytes(data))

    def send_periodic(self, can_id: int, data: bytes | list[int], period: float,
                      remote: bool = False) -> PeriodicTask:
        """Register a periodic frame (heartbeats)."""
        task = PeriodicTask(self, can_id, bytes(data), period, self._clock())
        self.periodic.append(task)
        return task

    def check(self) -> None:
        """canopen compatibility."""


@dataclass
class _Encoder:
    leg: int
    node: canopen.LocalNode
    tpdo_id: int
    counter: int = 0
    last_frame: Frame | None = None
    dropped: bool = False
    frozen: bool = False
    alarm: bool = False


@dataclass
class _Drive:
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
    sent_key: int = -1  # state bits + following-error bit last sent


class LegNodes:
    """Six encoder and six drive nodes on one plant; see the module docstring."""

    def __init__(self, plant: Plant, send: SendFn, clock: Callable[[], int] = time.monotonic_ns,
                 drive_status_every: int = cp.DRIVE_STATUS_EVERY) -> None:
        self.plant = plant
        self._send = send
        self._clock = clock
        self.lock = threading.RLock()
        self._outbox: list[Frame] = []
        self.network = SimNetwork(lambda i, d: self._outbox.append((i, d)), clock)
        self.drive_status_every = drive_status_every
        self.sync_count = 0
        self.frames_in = 0
        self.frames_out = 0
        self.silent_heartbeats: set[int] = set()
        self.encoders: list[_Encoder] = []
        self.drives: list[_Drive] = []
        self.nodes: dict[int, canopen.LocalNode] = {}
        self._handlers: dict[int, Callable[[bytes], None]] = {cp.SYNC_ID: lambda _d: self._on_sync()}
        for leg in range(cp.LEGS):
            enc_id, drv_id = cp.ENCODER_NODE_IDS[leg], cp.DRIVE_NODE_IDS[leg]
            enc_node = self._make_node(enc_id, "encoder")
            drv_node = self._make_node(drv_id, "drive")
            self.encoders.append(_Encoder(leg, enc_node, cp.TPDO1_BASE + enc_id))
            self.drives.append(_Drive(leg, drv_node, cp.TPDO1_BASE + drv_id))
            self._handlers[cp.RPDO1_BASE + drv_id] = functools.partial(self._on_setpoint, leg)
            self._handlers[cp.RPDO2_BASE + drv_id] = functools.partial(self._on_control, leg)
        self.network.subscribe(cp.NMT_ID, self._after_nmt)

    def _make_node(self, node_id: int, role: str) -> canopen.LocalNode:
        od = canopen.import_od(str(cp.eds_path(role)), node_id=node_id)
        node = canopen.LocalNode(node_id, od)
        node.associate_network(self.network)  # type: ignore[arg-type]
        def read(index: int, subindex: int, od: object) -> int | None:
            return self._sdo_read(node_id, index)

        def write(index: int, subindex: int, od: object, data: bytes) -> None:
            self._sdo_write(node_id, index, data)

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

    def deliver(self, frames: list[Frame]) -> None:
        """Frames from the bus (other stations); answers go to `send`."""
        with self.lock:
            for can_id, data in frames:
                self.frames_in += 1
                handler = self._handlers.get(can_id)
                if handler is not None:
                    try:
                        handler(data)
                    except cp.FrameError as exc:
                        logger.warning("sim node ignored frame 0x%03X: %s", can_id, exc)
                else:
                    self.network.notify(can_id, data, time.time())
            self._flush()

    def tick(self) -> None:
        """Advance the plant, run the drive monitors, send due heartbeats."""
        with self.lock:
            now = self._clock()
            self._advance(now)
            for task in list(self.network.periodic):
                if now >= task.due_ns:
                    task.due_ns += task.period_ns * max(1, (now - task.due_ns) // task.period_ns + 1)
                    if task.can_id - cp.HEARTBEAT_BASE not in self.silent_heartbeats:
                        self._outbox.append((task.can_id, task.data))
            self._flush()

    def _flush(self) -> None:
        if self._outbox:
            frames, self._outbox = self._outbox, []
            self.frames_out += len(frames)
            self._send(frames)

    # --- plant and drive logic -----------------------------------------------------------------------------

    def _advance(self, now: int) -> None:
        dt = self.plant.advance(now)
        if dt <= 0:
            return
        for drv in self.drives:
            if drv.state in (cp.DriveState.ACTIVE, cp.DriveState.HOLD):
                i = drv.leg
                err = abs(self.plant.target[i] - self.plant.position[i])
                if err > drv.following_limit_mm and abs(self.plant.velocity[i]) < STALL_SPEED_MM_S:
                    drv.stall_s += dt
                    if drv.stall_s > STALL_TIME_S:
                        drv.following_error = True
                        self._fault(drv, cp.EMCY_FOLLOWING_ERROR, 0x21)
                else:
                    drv.stall_s = 0.0
            self._send_status_if_changed(drv)

    def _operational(self, node: canopen.LocalNode) -> bool:
        return node.nmt.state == "OPERATIONAL"

    def _on_sync(self) -> None:
        now = self._clock()
        self._advance(now)
        self.sync_count += 1
        out = self._outbox
        for enc in self.encoders:
            if enc.dropped or not self._operational(enc.node):
                continue
            if enc.frozen and enc.last_frame is not None:
                out.append(enc.last_frame)
                continue
            enc.counter = (enc.counter + 1) & cp.ENC_COUNTER_MASK
            value = self.plant.encoder_reading(enc.leg)
            lo, hi = self.plant.stroke[enc.leg]
            status = enc.counter | (cp.ENC_ALARM if enc.alarm else 0)
            if not lo - 1.0 <= value <= hi + 1.0:
                status |= cp.ENC_OUT_OF_RANGE
            enc.last_frame = (enc.tpdo_id, cp.encode_encoder_tpdo(value, status))
            out.append(enc.last_frame)
        if self.sync_count % self.drive_status_every == 0:
            for drv in self.drives:
                if self._operational(drv.node):
                    out.append(self._status_frame(drv))

    def _status_word(self, drv: _Drive) -> int:
        i = drv.leg
        word = int(drv.state)
        if drv.at_limit or self.plant.position[i] in self.plant.stroke[i]:
            word |= cp.SW_AT_LIMIT
        if abs(self.plant.target[i] - self.plant.position[i]) < IN_POSITION_MM:
            word |= cp.SW_IN_POSITION
        if drv.following_error:
            word |= cp.SW_FOLLOWING_ERROR
        return word

    def _status_frame(self, drv: _Drive) -> Frame:
        word = self._status_word(drv)
        drv.sent_key = word & (cp.SW_STATE_MASK | cp.SW_FOLLOWING_ERROR)
        return drv.status_id, cp.encode_drive_status(word, self.plant.encoder_reading(drv.leg))

    def _send_status_if_changed(self, drv: _Drive) -> None:
        key = int(drv.state) | (cp.SW_FOLLOWING_ERROR if drv.following_error else 0)
        if key != drv.sent_key and self._operational(drv.node):
            self._outbox.append(self._status_frame(drv))

    def _set_state(self, drv: _Drive, state: cp.DriveState) -> None:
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
        self._send_status_if_changed(drv)

    def _fault(self, drv: _Drive, code: int, register: int) -> None:
        if drv.state == cp.DriveState.FAULT:
            return
        self._set_state(drv, cp.DriveState.FAULT)
        drv.node.emcy.send(code, register)
        logger.info("sim drive of leg %d: FAULT, EMCY 0x%04X", drv.leg + 1, code)

    def _on_setpoint(self, leg: int, data: bytes) -> None:
        drv = self.drives[leg]
        if not self._operational(drv.node):
            return
        value = cp.decode_setpoint(data)
        self._advance(self._clock())
        drv.setpoint_mm = value
        if drv.state == cp.DriveState.ACTIVE:
            self.plant.target[leg], drv.at_limit = self.plant.clamp_to_stroke(leg, value)

    def _on_control(self, leg: int, data: bytes) -> None:
        drv = self.drives[leg]
        if not self._operational(drv.node):
            return
        word = cp.decode_control(data)
        self._advance(self._clock())
        self._apply_control(drv, word)

    def _apply_control(self, drv: _Drive, word: int) -> None:
        rising_reset = word & cp.CW_RESET_FAULT and not drv.control_word & cp.CW_RESET_FAULT
        drv.control_word = word
        if drv.state == cp.DriveState.FAULT:
            if rising_reset:
                drv.node.emcy.reset()
                self._set_state(drv, cp.DriveState.DISABLED)
            return
        if word & cp.CW_ENABLE and word & cp.CW_ACTIVE:
            self._set_state(drv, cp.DriveState.ACTIVE)
        elif word & cp.CW_ENABLE:
            self._set_state(drv, cp.DriveState.HOLD)
        else:
            self._set_state(drv, cp.DriveState.DISABLED)

    # --- NMT and SDO --------------------------------------------------------------------------------------

    def _reboot(self, node: canopen.LocalNode) -> None:
        node.nmt.send_command(cp.NMTCommand.RESET_NODE)  # state INITIALISING: boot-up message
        node.nmt.send_command(cp.NMTCommand.PRE_OPERATIONAL)  # heartbeat producer starts (0x1017)
        for drv in self.drives:
            if drv.node is node:
                self._set_state(drv, cp.DriveState.DISABLED)
                drv.control_word = 0
        for enc in self.encoders:
            if enc.node is node:
                enc.counter, enc.last_frame = 0, None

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
            elif not self._operational(node):
                for drv in self.drives:
                    if drv.node is node and drv.state == cp.DriveState.ACTIVE:
                        self._set_state(drv, cp.DriveState.HOLD)  # PDOs stopped: hold position

    def _sdo_read(self, node_id: int, index: int) -> int | None:
        """Live values for SDO uploads (canopen read callback); None means "use the stored value"."""
        leg = (node_id & 0x0F) - 1
        if node_id in cp.ENCODER_NODE_IDS and index == cp.OD_POSITION_VALUE:
            return cp.mm_to_counts(self.plant.encoder_reading(leg))
        if node_id in cp.DRIVE_NODE_IDS:
            drv = self.drives[leg]
            if index == cp.OD_STATUS_WORD:
                return self._status_word(drv)
            if index == cp.OD_ACTUAL_VALUE:
                return cp.mm_to_counts(self.plant.encoder_reading(leg))
            if index == cp.OD_FOLLOWING_LIMIT:
                return cp.mm_to_counts(drv.following_limit_mm)
        return None

    def _sdo_write(self, node_id: int, index: int, data: bytes) -> None:
        """Apply SDO downloads that change behaviour (canopen write callback)."""
        if node_id in cp.DRIVE_NODE_IDS and index == cp.OD_FOLLOWING_LIMIT:
            limit = cp.counts_to_mm(int.from_bytes(bytes(data[:4]), "little", signed=True))
            self.drives[(node_id & 0x0F) - 1].following_limit_mm = limit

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
            drv = next((d for d in self.drives if d.node is node), None)
            if drv is not None and fault and code != cp.EMCY_RESET:
                self._set_state(drv, cp.DriveState.FAULT)
            node.emcy.send(code, register, data)
            self._flush()

    def set_leg_stuck(self, leg: int, stuck: bool = True) -> None:
        """Make leg `leg` (0-based) stick (it stops moving; its drive detects a following error)."""
        with self.lock:
            self._advance(self._clock())
            self.plant.stuck[leg] = stuck
