"""Host side of the leg CAN network: six CiA 406-style encoders and six CiA 408-style servo-valve drives.

`LegNetwork(bus)` takes a `can.BusABC` that the caller opened and never opens or shuts it. It routes frames by
CAN id (`subscribe(can_id, cb)` / `notify(can_id, data, timestamp)`, canopen `Network` style, so a test can
push frames without threads) and is also a network object for canopen's `RemoteNode`: NMT commands and SDO go
through the canopen library, with the object dictionaries of drivers/eds/. The cyclic PDOs (SYNC, encoder
TPDOs, set-point RPDOs) use the thin codecs of `drivers.can_protocol` straight over python-can: ~1.3 µs per
received TPDO including the freshness bookkeeping, against ~8.5 µs through canopen's PDO maps
(benchmarks/bench_can.py, `pdo_decode`). Both would hold 500 Hz; the thin layer keeps the hot path short and
its freshness logic under one lock, and the cost that matters is the serial adapter (see drivers/slcan.py).

Typical loop (the HIL controller)::

    with can.Bus(interface="slcan", channel=port, bitrate=1_000_000) as bus, LegNetwork(bus) as legs:
        legs.start_nodes(); legs.wait_nmt_state(NMTState.OPERATIONAL, 1.0)
        legs.enable(); legs.wait_drive_state(DriveState.ACTIVE, 1.0)
        while running:
            t = legs.send_sync()                         # time.monotonic_ns() of the SYNC
            r = legs.wait_fresh(t, timeout_s=0.0015)     # all six readings sampled on that SYNC, or StaleReadingError
            legs.send_setpoints(next_readings_mm)        # set-points in sensor-reading mm
            legs.check_health(max_heartbeat_age_s=0.35)  # HeartbeatLost / NodeFault

Readings are mm (sensor readings, not leg lengths); timestamps are `time.monotonic_ns()` at reception.
A reading is *fresh* when its measurement counter advanced and its alarm bit is clear, so a frozen encoder
(same frame repeated) shows as a stale reading just like a silent one. Errors in callbacks are logged with
`logger.exception` and counted; the receive thread logs and counts bus errors and never dies silently
(`health().receive_errors`, `.callback_errors`, `.error_frames`, `.receiver_alive`). `check_health()` raises
BusError for any new error frame, receive failure or handler failure since the previous check, and when the
receive thread is not running: the controller, which calls it every few cycles, then stops the platform.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import canopen
import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers import can_protocol as cp
from drivers.errors import (
    BusError,
    HeartbeatLost,
    NodeFault,
    NodeStateError,
    ProtocolError,
    StaleReadingError,
)

logger = logging.getLogger(__name__)

Callback = Callable[[int, bytearray, float], None]
FrameTap = Callable[[str, int, bytes, int], None]  # (direction "rx"/"tx", CAN id, data, time.monotonic_ns())
Readings = NDArray[np.float64]  # (6,) sensor readings, mm

_ENC = struct.Struct("<iB")
_NEVER = -(2**62)


@dataclass(frozen=True)
class LegReadings:
    """A snapshot of the six encoders: readings (6,) mm, reception times (6,) ns, ages (6,) s, status bytes."""

    readings_mm: Readings
    timestamps_ns: NDArray[np.int64]
    age_s: NDArray[np.float64]
    status: tuple[int, ...]


@dataclass(frozen=True)
class NodeHealth:
    """What the host knows of one node: heartbeat age (s, inf if none yet), NMT state, last EMCY, drive state."""

    node_id: int
    role: str  # "encoder" or "drive"
    leg: int  # 1-based
    nmt_state: cp.NMTState | None
    heartbeat_age_s: float
    emcy_active: bool
    last_emcy: cp.Emcy | None
    emcy_count: int
    drive_state: cp.DriveState | None
    status_word: int | None


@dataclass(frozen=True)
class NetworkHealth:
    """Health of all twelve nodes plus the receive-side error counters."""

    nodes: tuple[NodeHealth, ...]
    frames_received: int
    receive_errors: int
    callback_errors: int
    protocol_errors: int
    last_error: str
    error_frames: int = 0  # CAN error frames reported by the interface
    receiver_alive: bool = True  # False once the receive thread has stopped after start()

    def problems(self, max_heartbeat_age_s: float) -> list[str]:
        """Readable list of everything wrong (lost heartbeats, active EMCY, drives in FAULT)."""
        out = [] if self.receiver_alive else ["the CAN receive thread is not running"]
        if self.error_frames:
            out.append(f"{self.error_frames} CAN error frames")
        for n in self.nodes:
            name = f"{n.role} of leg {n.leg} (node 0x{n.node_id:02X})"
            if n.heartbeat_age_s > max_heartbeat_age_s:
                out.append(f"{name}: heartbeat lost ({n.heartbeat_age_s:.3f} s old)")
            if n.emcy_active and n.last_emcy is not None:
                out.append(f"{name}: EMCY 0x{n.last_emcy.code:04X}")
            if n.drive_state == cp.DriveState.FAULT:
                out.append(f"{name}: drive in FAULT")
        return out


class _Node:
    """Mutable per-node record, guarded by LegNetwork._cond."""

    def __init__(self, node_id: int, role: str, leg: int) -> None:
        self.node_id = node_id
        self.role = role
        self.leg = leg
        self.heartbeat_ns = _NEVER
        self.nmt_state: int | None = None
        self.emcy: cp.Emcy | None = None
        self.emcy_ns = _NEVER
        self.emcy_active = False
        self.emcy_count = 0
        self.status_word: int | None = None
        self.actual_mm = math.nan
        self.status_ns = _NEVER


class LegNetwork:
    """The six encoders and six drives on a bus the caller owns; see the module docstring."""

    def __init__(self, bus: can.BusABC, *, encoder_ids: Sequence[int] = cp.ENCODER_NODE_IDS,
                 drive_ids: Sequence[int] = cp.DRIVE_NODE_IDS, poll_s: float = 0.05,
                 use_canopen_nodes: bool = True) -> None:
        if len(encoder_ids) != cp.LEGS or len(drive_ids) != cp.LEGS:
            raise ValueError(f"need {cp.LEGS} encoder and {cp.LEGS} drive node ids")
        self.bus = bus
        self.encoder_ids = tuple(encoder_ids)
        self.drive_ids = tuple(drive_ids)
        self._poll_s = poll_s
        self._subscribers: dict[int, list[Callback]] = {}
        self._taps: list[FrameTap] = []
        self._send_lock = threading.Lock()
        self._send_batch: Callable[[list[can.Message]], None] | None = getattr(bus, "send_batch", None)
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._frames = 0
        self._receive_errors = 0
        self._callback_errors = 0
        self._protocol_errors = 0
        self._last_error = ""
        self._error_frames = 0
        self._receiver_died = ""
        self._checked = (0, 0, 0)  # error frames, receive errors, callback errors at the last check_health
        # encoder state, plain lists: the hot path stays out of numpy
        self._values = [math.nan] * cp.LEGS
        self._status = [0] * cp.LEGS
        self._rx_ns = [_NEVER] * cp.LEGS
        self._fresh_ns = [_NEVER] * cp.LEGS
        self._counter = [-1] * cp.LEGS
        self._wait_since: int | None = None
        self._nodes: dict[int, _Node] = {}
        self._enc_leg = {cp.TPDO1_BASE + nid: i for i, nid in enumerate(self.encoder_ids)}
        self._drive_leg = {cp.TPDO1_BASE + nid: i for i, nid in enumerate(self.drive_ids)}
        for i, nid in enumerate(self.encoder_ids):
            self._nodes[nid] = _Node(nid, "encoder", i + 1)
            self.subscribe(cp.TPDO1_BASE + nid, self._on_encoder)
        for i, nid in enumerate(self.drive_ids):
            self._nodes[nid] = _Node(nid, "drive", i + 1)
            self.subscribe(cp.TPDO1_BASE + nid, self._on_drive_status)
        for nid in self._nodes:
            self.subscribe(cp.HEARTBEAT_BASE + nid, self._on_heartbeat)
            self.subscribe(cp.EMCY_BASE + nid, self._on_emcy)
        self._control_ids = [cp.RPDO2_BASE + nid for nid in self.drive_ids]
        self._setpoint_ids = [cp.RPDO1_BASE + nid for nid in self.drive_ids]
        # canopen: NMT master and one RemoteNode (SDO client, EDS object dictionary) per node
        self.nmt = canopen.nmt.NmtMaster(0)
        self.nmt.network = self  # type: ignore[assignment]
        self.nodes: dict[int, canopen.RemoteNode] = {}
        if use_canopen_nodes:
            for nid in self._nodes:
                eds = cp.eds_path(self._nodes[nid].role)
                node = canopen.RemoteNode(nid, str(eds))
                node.associate_network(self)  # type: ignore[arg-type]
                self.nodes[nid] = node

    # --- canopen-style network interface ---------------------------------------------------------------

    def subscribe(self, can_id: int, callback: Callback) -> None:
        """Call `callback(can_id, data, timestamp)` for every frame with this CAN id."""
        self._subscribers[can_id] = [*self._subscribers.get(can_id, []), callback]

    def unsubscribe(self, can_id: int, callback: Callback | None = None) -> None:
        """Stop calling `callback` (or every callback, if None) for this CAN id."""
        if callback is None:
            self._subscribers.pop(can_id, None)
        else:
            self._subscribers[can_id] = [c for c in self._subscribers.get(can_id, []) if c != callback]

    def add_frame_tap(self, tap: FrameTap) -> None:
        """Also hand every received and sent frame to `tap` (a logger); it must not block."""
        self._taps = [*self._taps, tap]

    def _tap(self, direction: str, can_id: int, data: bytes | bytearray) -> None:
        now = time.monotonic_ns()
        for tap in self._taps:
            try:
                tap(direction, can_id, bytes(data), now)
            except Exception as exc:
                self._callback_errors += 1
                self._last_error = repr(exc)
                logger.exception("frame tap %r failed", tap)

    def notify(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """Feed one received frame to its subscribers; errors are logged and counted, never raised."""
        self._frames += 1
        if self._taps:
            self._tap("rx", can_id, data)
        callbacks = self._subscribers.get(can_id)
        if not callbacks:
            return
        for callback in callbacks:
            try:
                callback(can_id, bytearray(data), timestamp)
            except ProtocolError as exc:
                self._protocol_errors += 1
                self._last_error = str(exc)
                logger.warning("frame 0x%03X rejected: %s", can_id, exc)
            except Exception as exc:
                self._callback_errors += 1
                self._last_error = repr(exc)
                logger.exception("callback %r for CAN id 0x%03X failed", callback, can_id)

    def send_message(self, can_id: int, data: bytes | bytearray | Sequence[int], remote: bool = False) -> None:
        """Send one frame on the bus (thread safe); raises can.CanError if the interface refuses it."""
        self.send_messages([(can_id, bytes(data))], remote)

    def send_messages(self, frames: Sequence[tuple[int, bytes]], remote: bool = False) -> None:
        """Send frames back to back, in order (thread safe); raises can.CanError if the interface refuses one.

        A bus with `send_batch` (the `stewart_slcan` adapter) gets them in one write: one system call and one
        hand-over of the interpreter lock per batch instead of one per frame, which is what a 500 Hz loop in
        Python pays for. Other buses get them one `send` at a time.
        """
        messages = [can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
                    for can_id, data in frames]
        with self._send_lock:
            if self._send_batch is not None:
                self._send_batch(messages)
            else:
                for msg in messages:
                    self.bus.send(msg)
        if self._taps:
            for msg in messages:
                self._tap("tx", msg.arbitration_id, msg.data)

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> can.CyclicSendTaskABC:
        """Let the bus send a frame every `period` s (canopen compatibility, e.g. node guarding)."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        task = self.bus.send_periodic(msg, period)
        assert isinstance(task, can.CyclicSendTaskABC)
        return task

    def check(self) -> None:
        """canopen compatibility: the receive thread never stops on errors, so there is nothing to raise."""

    # --- receive thread ---------------------------------------------------------------------------------

    def start(self) -> LegNetwork:
        """Start the receive thread (idempotent)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._receiver_died = ""
            self._thread = threading.Thread(target=self._run, name="can-legnetwork-rx", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop and join the receive thread; the bus stays open (it belongs to the caller)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for node in self.nodes.values():
            node.remove_network()
        self.nodes = {}

    def __enter__(self) -> LegNetwork:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        try:
            self._receive_loop()
        except BaseException as exc:  # never die silently: check_health() reports it from now on
            self._receiver_died = repr(exc)
            logger.exception("the CAN receive thread died; check_health() reports it")

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=self._poll_s)
            except Exception as exc:
                self._receive_errors += 1
                self._last_error = repr(exc)
                logger.exception("receiving from the CAN bus failed (%d errors so far)", self._receive_errors)
                self._stop.wait(0.05)
                continue
            if msg is None or msg.is_remote_frame:
                continue
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            self.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _on_error_frame(self, msg: can.Message) -> None:
        self._error_frames += 1
        self._last_error = f"CAN error frame (id 0x{msg.arbitration_id:X}, data {bytes(msg.data).hex() or '-'})"
        if self._error_frames == 1 or self._error_frames % 1000 == 0:
            logger.warning("%s; %d error frames so far", self._last_error, self._error_frames)

    # --- callbacks --------------------------------------------------------------------------------------

    def _on_encoder(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._enc_leg[can_id]
        if len(data) != 5:
            raise ProtocolError(f"encoder of leg {leg + 1} sent {len(data)} bytes, the TPDO has 5; "
                                "check its PDO mapping (0x1A00) against drivers/eds/leg_encoder.eds")
        counts, status = _ENC.unpack(data)
        with self._cond:
            self._values[leg] = counts / cp.COUNTS_PER_MM
            self._status[leg] = status
            self._rx_ns[leg] = now
            counter = status & cp.ENC_COUNTER_MASK
            if not status & cp.ENC_ALARM and counter != self._counter[leg]:
                self._fresh_ns[leg] = now
            self._counter[leg] = counter
            since = self._wait_since
            if since is not None and min(self._fresh_ns) >= since:
                self._cond.notify_all()

    def _on_drive_status(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._drive_leg[can_id]
        try:
            word, actual = cp.decode_drive_status(data)
        except cp.FrameError as exc:
            raise ProtocolError(f"drive of leg {leg + 1}: {exc}; check its TPDO1 mapping (0x1A00)") from exc
        node = self._nodes[self.drive_ids[leg]]
        with self._cond:
            node.status_word = word
            node.actual_mm = actual
            node.status_ns = now
            self._cond.notify_all()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = self._nodes[can_id - cp.HEARTBEAT_BASE]
        if len(data) != 1:
            raise ProtocolError(f"heartbeat of node 0x{node.node_id:02X} has {len(data)} bytes, expected 1")
        with self._cond:
            node.heartbeat_ns = time.monotonic_ns()
            node.nmt_state = data[0] & 0x7F
            if data[0] == cp.NMTState.BOOTUP:
                node.emcy_active = False
            self._cond.notify_all()

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = self._nodes[can_id - cp.EMCY_BASE]
        try:
            emcy = cp.decode_emcy(data)
        except cp.FrameError as exc:
            raise ProtocolError(f"EMCY of node 0x{node.node_id:02X}: {exc}") from exc
        with self._cond:
            node.emcy = emcy
            node.emcy_ns = time.monotonic_ns()
            node.emcy_active = emcy.code != cp.EMCY_RESET
            node.emcy_count += emcy.code != cp.EMCY_RESET
            self._cond.notify_all()
        if emcy.code != cp.EMCY_RESET:
            logger.warning("EMCY 0x%04X (register 0x%02X) from %s of leg %d", emcy.code, emcy.register,
                           node.role, node.leg)

    # --- cyclic exchange --------------------------------------------------------------------------------

    def send_sync(self) -> int:
        """Send a SYNC; returns its `time.monotonic_ns()` (pass it to `wait_fresh`)."""
        now = time.monotonic_ns()
        self.send_message(cp.SYNC_ID, b"")
        return now

    def latest_readings(self, max_age_s: float | None = None) -> LegReadings:
        """The latest readings (6,) mm with reception times and ages; StaleReadingError if older than max_age_s."""
        with self._cond:
            snap = self._snapshot_locked(time.monotonic_ns())
        if max_age_s is not None:
            old = [i for i in range(cp.LEGS) if not snap.age_s[i] <= max_age_s]
            if old:
                raise StaleReadingError(tuple(i + 1 for i in old), tuple(float(snap.age_s[i]) for i in old),
                                        f"allowed age {max_age_s * 1e3:.1f} ms")
        return snap

    def wait_fresh(self, since_ns: int, timeout_s: float) -> LegReadings:
        """Wait until all six encoders sent a fresh reading at or after `since_ns`; StaleReadingError on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._wait_since = since_ns
            try:
                while min(self._fresh_ns) < since_ns:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise self._stale_error_locked(since_ns)
                    self._cond.wait(remaining)
            finally:
                self._wait_since = None
            return self._snapshot_locked(time.monotonic_ns())

    def sync_and_wait(self, timeout_s: float = 0.002) -> LegReadings:
        """SYNC, then the six readings it triggered (see `wait_fresh`)."""
        return self.wait_fresh(self.send_sync(), timeout_s)

    def _snapshot_locked(self, now: int) -> LegReadings:
        stamps = np.array(self._fresh_ns, dtype=np.int64)
        ages = np.where(stamps == _NEVER, np.inf, (now - stamps) / 1e9)
        return LegReadings(np.array(self._values), stamps, ages, tuple(self._status))

    def _stale_error_locked(self, since_ns: int) -> StaleReadingError:
        now = time.monotonic_ns()
        legs, ages, why = [], [], []
        for i in range(cp.LEGS):
            if self._fresh_ns[i] >= since_ns:
                continue
            legs.append(i + 1)
            ages.append(math.inf if self._fresh_ns[i] == _NEVER else (now - self._fresh_ns[i]) / 1e9)
            if self._rx_ns[i] >= since_ns:
                reason = "alarm bit set" if self._status[i] & cp.ENC_ALARM else "measurement counter frozen"
                why.append(f"leg {i + 1}: frames arrive but {reason}")
        return StaleReadingError(tuple(legs), tuple(ages), "; ".join(why))

    def send_setpoints(self, readings_mm: ArrayLike) -> None:
        """Send six position set-points in sensor-reading mm (drives follow them only when ACTIVE)."""
        values = np.asarray(readings_mm, dtype=np.float64)
        if values.shape != (cp.LEGS,) or not np.all(np.isfinite(values)):
            raise ValueError(f"send_setpoints needs six finite readings in mm, got {values!r}")
        frames = [cp.encode_setpoint(float(v)) for v in values]  # all encoded before any is sent
        self.send_messages(list(zip(self._setpoint_ids, frames, strict=True)))

    # --- drive states -----------------------------------------------------------------------------------

    def send_control(self, control_word: int, legs: Sequence[int] | None = None) -> None:
        """Send a control word to the drives of `legs` (1-based; default all six)."""
        data = cp.encode_control(control_word)
        for leg in legs or range(1, cp.LEGS + 1):
            self.send_message(self._control_ids[leg - 1], data)

    def enable(self) -> None:
        """Drives to ACTIVE: hydraulics on, follow the set-points (they hold position until the first one)."""
        self.send_control(cp.CONTROL_ACTIVE)

    def hold(self) -> None:
        """Drives to HOLD: hydraulics on, hold the actual position, ignore set-points."""
        self.send_control(cp.CONTROL_HOLD)

    def disable(self) -> None:
        """Drives to DISABLED: valves closed."""
        self.send_control(cp.CONTROL_DISABLE)

    def reset_faults(self) -> None:
        """Clear drive faults (FAULT -> DISABLED) with a rising edge of the reset bit."""
        self.send_control(cp.CONTROL_DISABLE)
        self.send_control(cp.CONTROL_RESET)
        self.send_control(cp.CONTROL_DISABLE)

    def drive_states(self) -> list[cp.DriveState | None]:
        """The last reported state of each of the six drives (None before its first status TPDO)."""
        with self._cond:
            return [self._drive_state_locked(leg) for leg in range(1, cp.LEGS + 1)]

    def wait_drive_state(self, state: cp.DriveState, timeout_s: float, legs: Sequence[int] | None = None) -> None:
        """Wait until the drives of `legs` (1-based, default all) report `state`.

        NodeFault if one of them is in FAULT (unless FAULT is awaited), NodeStateError on timeout.
        """
        chosen = list(legs or range(1, cp.LEGS + 1))
        start_ns = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                states = {leg: self._drive_state_locked(leg) for leg in chosen}
                if all(s == state for s in states.values()):
                    return
                remaining = deadline - time.monotonic()
                # a FAULT reported during the wait ends it at once; an older one may still be reset
                faulted = [leg for leg, s in states.items() if s == cp.DriveState.FAULT and (
                    remaining <= 0 or self._nodes[self.drive_ids[leg - 1]].status_ns >= start_ns)]
                if state != cp.DriveState.FAULT and faulted:
                    leg = faulted[0]
                    raise NodeFault(self.drive_ids[leg - 1], f"drive of leg {leg} is in FAULT; read health() "
                                    "for its EMCY, fix the cause and call reset_faults()")
                if remaining <= 0:
                    names = ", ".join(f"leg {leg}: {s.name if s is not None else 'no status yet'}"
                                      for leg, s in states.items() if s != state)
                    raise NodeStateError(f"drives did not reach {state.name} within {timeout_s} s ({names}); "
                                         "are they OPERATIONAL (start_nodes())?")
                self._cond.wait(remaining)

    def _drive_state_locked(self, leg: int) -> cp.DriveState | None:
        word = self._nodes[self.drive_ids[leg - 1]].status_word
        return None if word is None else cp.status_state(word)

    # --- NMT, SDO, health ------------------------------------------------------------------------------

    def nmt_command(self, command: cp.NMTCommand, node_id: int = 0) -> None:
        """Send an NMT command to one node or, with node_id 0, to all."""
        self.send_message(cp.NMT_ID, cp.encode_nmt(command, node_id))

    def start_nodes(self) -> None:
        """NMT start all nodes (OPERATIONAL: PDOs flow)."""
        self.nmt.state = "OPERATIONAL"

    def stop_nodes(self) -> None:
        """NMT stop all nodes (STOPPED: only heartbeats and NMT)."""
        self.nmt.state = "STOPPED"

    def preoperational_nodes(self) -> None:
        """NMT pre-operational all nodes (SDO yes, PDO no)."""
        self.nmt.state = "PRE-OPERATIONAL"

    def reset_nodes(self) -> None:
        """NMT reset all nodes; they boot up to PRE-OPERATIONAL."""
        self.nmt.state = "RESET"

    def wait_nmt_state(self, state: cp.NMTState, timeout_s: float) -> None:
        """Wait until every node's heartbeat reports `state`; NodeStateError naming the others on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                behind = [n for n in self._nodes.values() if n.nmt_state != state]
                if not behind:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    names = ", ".join(f"0x{n.node_id:02X}: "
                                      f"{'no heartbeat' if n.nmt_state is None else hex(n.nmt_state)}" for n in behind)
                    raise NodeStateError(f"nodes not {state.name} after {timeout_s} s ({names}); "
                                         "check power, wiring, bit rate and node ids")
                self._cond.wait(remaining)

    def sdo_read(self, node_id: int, index: int, subindex: int = 0) -> bytes:
        """Read an object over SDO (canopen client); NodeFault if the node does not answer."""
        try:
            return bytes(self.nodes[node_id].sdo.upload(index, subindex))
        except KeyError:
            raise ValueError(f"unknown node id 0x{node_id:02X}") from None
        except (canopen.sdo.SdoAbortedError, canopen.sdo.SdoCommunicationError) as exc:
            raise NodeFault(node_id, f"SDO read 0x{index:04X}:{subindex} from node 0x{node_id:02X} failed: "
                            f"{exc}; is the node powered and not STOPPED?") from exc

    def sdo_write(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """Write an object over SDO (canopen client); NodeFault if the node refuses or does not answer."""
        try:
            self.nodes[node_id].sdo.download(index, subindex, data)
        except KeyError:
            raise ValueError(f"unknown node id 0x{node_id:02X}") from None
        except (canopen.sdo.SdoAbortedError, canopen.sdo.SdoCommunicationError) as exc:
            raise NodeFault(node_id, f"SDO write 0x{index:04X}:{subindex} to node 0x{node_id:02X} failed: "
                            f"{exc}; is the node powered and not STOPPED?") from exc

    def set_heartbeat_time(self, ms: int) -> None:
        """Set the producer heartbeat time (0x1017) of all twelve nodes over SDO."""
        for nid in self._nodes:
            self.sdo_write(nid, cp.OD_HEARTBEAT_TIME, 0, struct.pack("<H", ms))

    def device_name(self, node_id: int) -> str:
        """The manufacturer device name (0x1008) of a node, over SDO."""
        return self.sdo_read(node_id, cp.OD_DEVICE_NAME).decode("ascii", "replace")

    def health(self) -> NetworkHealth:
        """Heartbeat age, NMT state, EMCY and drive state of every node, plus the error counters."""
        now = time.monotonic_ns()
        with self._cond:
            nodes = tuple(NodeHealth(
                node_id=n.node_id, role=n.role, leg=n.leg,
                nmt_state=None if n.nmt_state is None else _nmt_state(n.nmt_state),
                heartbeat_age_s=math.inf if n.heartbeat_ns == _NEVER else (now - n.heartbeat_ns) / 1e9,
                emcy_active=n.emcy_active, last_emcy=n.emcy, emcy_count=n.emcy_count,
                drive_state=None if n.status_word is None else cp.status_state(n.status_word),
                status_word=n.status_word) for n in self._nodes.values())
        return NetworkHealth(nodes, self._frames, self._receive_errors, self._callback_errors,
                             self._protocol_errors, self._last_error, self._error_frames, self._receiver_ok())

    def _receiver_ok(self) -> bool:
        thread = self._thread
        return not self._receiver_died and (thread is None or thread.is_alive() or self._stop.is_set())

    def check_health(self, max_heartbeat_age_s: float = 0.35) -> None:
        """Raise BusError (error frames, receive or handler failures since the last check, receive thread not
        running), else HeartbeatLost or NodeFault for the first node that lost its heartbeat or reports a fault."""
        health = self.health()
        counts = (health.error_frames, health.receive_errors, health.callback_errors)
        new = [now - before for now, before in zip(counts, self._checked, strict=True)]
        self._checked = counts
        if not health.receiver_alive:
            raise BusError(f"the CAN receive thread is not running ({self._receiver_died or 'it stopped'}); "
                           "no frame is read. Fix: close and reopen the connection (see the log for the traceback)")
        if new[0]:
            raise BusError(f"{new[0]} CAN error frames since the last check ({counts[0]} in all; last: "
                           f"{health.last_error}). Fix: check the bus termination, wiring, bit rate and bus load")
        if new[1]:
            raise BusError(f"receiving from the CAN interface failed {new[1]} times since the last check "
                           f"(last: {health.last_error}). Fix: check the adapter, its cable and its driver")
        if new[2]:
            raise BusError(f"{new[2]} frame handlers failed since the last check (last: {health.last_error}); "
                           "the readings may be incomplete. Fix: see the log for the traceback")
        for n in health.nodes:
            name = f"{n.role} of leg {n.leg} (node 0x{n.node_id:02X})"
            if n.heartbeat_age_s > max_heartbeat_age_s:
                raise HeartbeatLost(n.node_id, f"{name}: no heartbeat for {n.heartbeat_age_s:.3f} s "
                                    f"(allowed {max_heartbeat_age_s} s); check its power and CAN connection")
            if n.emcy_active and n.last_emcy is not None:
                raise NodeFault(n.node_id, f"{name}: EMCY 0x{n.last_emcy.code:04X} register "
                                f"0x{n.last_emcy.register:02X}; fix the cause, then reset_faults()")
            if n.drive_state == cp.DriveState.FAULT:
                raise NodeFault(n.node_id, f"{name} is in FAULT; fix the cause, then reset_faults()")


def _nmt_state(code: int) -> cp.NMTState | None:
    try:
        return cp.NMTState(code)
    except ValueError:
        return None
