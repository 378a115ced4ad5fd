"""`DriveBank`: the six CiA 408 drives on the host: control words and set-points, states, the state setter.

Each cycle one batch of RPDOs (`BusNetwork.send_messages`): per drive the control word it is meant to hold
and the set-point, in the layout of its device file (drivers.canopen.drive_layout); while the loop commands
nothing, the same again as last sent (`send_held`). The state of each drive
is what the status word 0x6041 of its last status TPDO said. `set_state` is the profile's state setter, in
the shape of canopen's `BaseNode402`: the masks per state and the control word per transition are
drivers.canopen.cia408's tables; it steps INIT -> DISABLED -> HOLD -> ACTIVE (or down), one control word
at a time, and reads the status word back over SDO (canopen's client) after each, within a deadline.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable, Sequence

from drivers.can import BusNetwork, MultiBusNetwork
from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.drive_layout import DriveCodec
from drivers.canopen.encoders import NEVER
from drivers.errors import NodeFault, NodeStateError, ProtocolError

State = c408.DeviceState
logger = logging.getLogger(__name__)
POLL_S = 0.002  # between two status-word reads while a step is awaited
INF = float("inf")


class DriveBank:
    """Control words, set-points and the last status of each drive; see the module docstring."""

    def __init__(self, network: BusNetwork | MultiBusNetwork, drive_ids: Sequence[int], codecs: Sequence[DriveCodec],
                 sdo_read: Callable[[int, int, int], bytes] | None = None) -> None:
        self._network = network
        self.drive_ids = tuple(drive_ids)
        self.codecs = tuple(codecs)
        self._sdo_read = sdo_read
        self._cond = threading.Condition()
        self._status_word: list[int | None] = [None] * cp.LEGS
        self._actual_mm: list[float | None] = [None] * cp.LEGS
        self._status_ns = [NEVER] * cp.LEGS
        self.control_words = [c408.CONTROL_WORDS[State.INIT]] * cp.LEGS
        self._last_mm: list[float | None] = [None] * cp.LEGS  # the last set-point sent
        self._sent = [False] * cp.LEGS  # a control word was sent to it (this session commands it)
        self._control_lock = threading.Lock()  # a state change and the idle loop's RPDOs one after the other
        self._leg = {c.tpdo.cob_id: i for i, c in enumerate(self.codecs)}
        # the hot path for drives with one RPDO carrying both (the shipped and most vendors'): per leg its
        # COB-ID, pack, slots, a reused value list and the scale; others go through DriveCodec.encode
        self._fast = [(c.rx[0].pdo.cob_id, c.rx[0].frame.pack, c.rx[0].control, c.rx[0].setpoint,
                       list(c.rx[0].values), c.counts_per_mm, c.offset_mm)
                      if len(c.rx) == 1 and c.rx[0].control is not None and c.rx[0].setpoint is not None else None
                      for c in self.codecs]
        for can_id in self._leg:
            network.subscribe(can_id, self._on_drive_status)

    def _on_drive_status(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._leg[can_id]
        try:
            word, actual = self.codecs[leg].decode(data)
        except ValueError as exc:
            raise ProtocolError(f"drive of leg {leg + 1}: {exc}; check its status TPDO mapping (0x1A00-) "
                                "against its device file in the rig file") from exc
        with self._cond:
            self._status_word[leg] = word
            self._actual_mm[leg] = actual
            self._status_ns[leg] = now
            self._cond.notify_all()

    # --- the cycle --------------------------------------------------------------------------------------

    def send_setpoints(self, readings_mm: Sequence[float]) -> None:
        """Send six set-points in sensor-reading mm with each drive's control word (one batch)."""
        self._network.send_messages(self.setpoint_frames(readings_mm))

    def setpoint_frames(self, readings_mm: Sequence[float]) -> list[tuple[int, bytes]]:
        """The RPDOs of six set-points in sensor-reading mm with each drive's control word, for the caller to
        send now (the loop sends them in its cycle's batch, after the SYNC); ValueError before any is made."""
        frames: list[tuple[int, bytes]] = []
        words, last = self.control_words, self._last_mm
        if len(readings_mm) != cp.LEGS:
            raise ValueError(f"send_setpoints needs six finite readings in mm, got {list(readings_mm)!r}")
        for leg, fast in enumerate(self._fast):
            value = float(readings_mm[leg])
            if value != value or value in (INF, -INF):
                raise ValueError(f"send_setpoints needs six finite readings in mm, got {list(readings_mm)!r}")
            if fast is None:
                frames += self.codecs[leg].encode(words[leg], value)
            else:
                cob_id, pack, control, setpoint, values, per_mm, offset = fast
                values[control] = words[leg]
                values[setpoint] = round((value + offset) * per_mm)
                try:
                    frames.append((cob_id, pack(*values)))  # all encoded before any is sent
                except struct.error:
                    raise ValueError(f"set-point {value} mm of leg {leg + 1} does not fit its object") from None
        for leg in range(cp.LEGS):
            last[leg] = float(readings_mm[leg])
        return frames

    def send_control(self, control_word: int, legs: Sequence[int] | None = None,
                     fallback_mm: Sequence[float] | None = None) -> None:
        """Set the control word of `legs` (1-based; default all six) and send their RPDOs now, with the last
        set-point `fallback_mm` (the measured readings; else the last set-point sent, else the drive's actual
        from its TPDO or over SDO)."""
        chosen = list(legs or range(1, cp.LEGS + 1))
        frames: list[tuple[int, bytes]] = []
        with self._control_lock:
            for leg in chosen:
                self.control_words[leg - 1] = control_word
                frames += self.codecs[leg - 1].encode(control_word, self._setpoint_for(leg, fallback_mm))
            if fallback_mm is not None:  # what the drives were told to follow, should this word be ACTIVE
                for leg in chosen:
                    value = float(fallback_mm[leg - 1])
                    if value == value:
                        self._last_mm[leg - 1] = value
            for leg in chosen:
                self._sent[leg - 1] = True
            self._network.send_messages(frames)

    def send_held(self) -> None:
        """The RPDOs again, as they were last sent: each drive's control word and its last set-point (else its
        actual from the TPDO), for the loop while it commands nothing (a drive may fault when its RPDOs stop,
        cia408.md). Only drives that this session has sent a control word; none while a state change is being
        sent (its own frames go out then); never an SDO read."""
        if not self._control_lock.acquire(blocking=False):
            return
        try:
            frames: list[tuple[int, bytes]] = []
            for leg, (codec, word) in enumerate(zip(self.codecs, self.control_words, strict=True)):
                value = self._last_mm[leg] if self._last_mm[leg] is not None else self._actual_mm[leg]
                if self._sent[leg] and value is not None and value == value:
                    frames += codec.encode(word, value)
            if frames:
                self._network.send_messages(frames)
        finally:
            self._control_lock.release()

    def _setpoint_for(self, leg: int, fallback_mm: Sequence[float] | None) -> float:
        for value in (None if fallback_mm is None else float(fallback_mm[leg - 1]), self._last_mm[leg - 1],
                      self._actual_mm[leg - 1]):
            if value is not None and value == value:
                return value
        codec = self.codecs[leg - 1]
        if self._sdo_read is not None:  # the drive's own actual position, read now
            raw = self._sdo_read(self.drive_ids[leg - 1], *codec.actual_object)
            return codec.reading_mm(int.from_bytes(raw[:4], "little", signed=True))
        raise ProtocolError(f"drive of leg {leg}: no set-point to send with its control word yet (no reading "
                            "and no actual position); wait for the encoders' readings first")

    def current_setpoints(self) -> list[float]:
        """Per drive the set-point a control word carries by default: the last sent, else its actual position
        (from its TPDO, else over SDO); nan where there is none."""
        out = []
        for leg in range(1, cp.LEGS + 1):
            try:
                out.append(self._setpoint_for(leg, None))
            except (ProtocolError, NodeFault):
                out.append(float("nan"))
        return out

    # --- states -----------------------------------------------------------------------------------------

    def status_words(self) -> list[int | None]:
        """The last status word of each drive (None before its first status TPDO)."""
        with self._cond:
            return list(self._status_word)

    def states(self) -> list[State | None]:
        """The last reported state of each of the six drives (None before its first status TPDO)."""
        with self._cond:
            return [None if w is None else c408.state_of(w) for w in self._status_word]

    def read_status(self, leg: int) -> int:
        """The status word of the drive of `leg` (1-based), read over SDO now."""
        if self._sdo_read is None:
            raise NodeStateError("no SDO client: this bank cannot read status words")
        return int.from_bytes(self._sdo_read(self.drive_ids[leg - 1], c408.OD_STATUS_WORD, 0)[:2], "little")

    def _error_code(self, leg: int) -> int | None:
        if self._sdo_read is None:
            return None
        try:
            return int.from_bytes(self._sdo_read(self.drive_ids[leg - 1], c408.OD_ERROR_CODE, 0)[:2], "little")
        except NodeFault:
            return None

    def _fault(self, leg: int, word: int) -> NodeFault:
        code = self._error_code(leg)
        what = f", error code 0x{code:04X} in 0x604E" if code else ""
        return NodeFault(self.drive_ids[leg - 1], f"drive of leg {leg} is in {c408.state_name(word)} (status word "
                         f"0x{word:04X}{what}). Fix: clear the cause (its EMCY and manual name the code), then "
                         "reset the fault")

    def _status_since(self, leg: int, since_ns: int) -> int | None:
        """The status word now: over SDO, or (a bank without an SDO client) from a TPDO received after
        `since_ns` (None while there is none)."""
        if self._sdo_read is not None:
            return self.read_status(leg)
        with self._cond:
            word = self._status_word[leg - 1]
            return word if self._status_ns[leg - 1] >= since_ns else None

    def set_state(self, target: State, timeout_s: float, legs: Sequence[int] | None = None,
                  fallback_mm: Sequence[float] | None = None) -> None:
        """Step the drives of `legs` (1-based, default all) to `target` of the chain INIT, DISABLED, HOLD,
        ACTIVE, checking each step's status word (over SDO, else by TPDO) within `timeout_s`; NodeFault if one
        is in a fault state, NodeStateError naming the leg, its state and its status word if a step does not
        come."""
        chosen = list(legs or range(1, cp.LEGS + 1))
        current: dict[int, State] = {}
        deadline = time.monotonic() + timeout_s
        for leg in chosen:
            word = self._status_since(leg, NEVER)
            while word is None and time.monotonic() < deadline:  # no TPDO yet: wait for one
                time.sleep(POLL_S)
                word = self._status_since(leg, NEVER)
            state = None if word is None else c408.state_of(word)
            if word is None:
                raise NodeStateError(f"drive of leg {leg} (node 0x{self.drive_ids[leg - 1]:02X}) reported no status "
                                     f"within {timeout_s} s. Fix: check its status TPDO and that it is OPERATIONAL")
            if state is None or state.fault:
                raise self._fault(leg, word)
            current[leg] = state
        paths = {leg: c408.steps(state, target) for leg, state in current.items()}
        for k in range(max((len(p) for p in paths.values()), default=0)):
            step = {leg: path[k] for leg, path in paths.items() if k < len(path)}
            sent_ns = time.monotonic_ns()
            for leg, state in step.items():
                self.send_control(c408.CONTROL_WORDS[state], [leg], fallback_mm)
            self._await(step, timeout_s, sent_ns)

    def _await(self, wanted: dict[int, State], timeout_s: float, sent_ns: int) -> None:
        deadline = time.monotonic() + timeout_s
        waiting = dict(wanted)
        words: dict[int, int | None] = {}
        while waiting:
            for leg in list(waiting):
                words[leg] = word = self._status_since(leg, sent_ns)
                found = None if word is None else c408.state_of(word)
                if found == waiting[leg]:
                    del waiting[leg]
                elif found is not None and found.fault and word is not None:
                    raise self._fault(leg, word)
            if waiting and time.monotonic() > deadline:
                leg, state = next(iter(waiting.items()))
                word = words.get(leg)
                raise NodeStateError(f"drive of leg {leg} (node 0x{self.drive_ids[leg - 1]:02X}) did not reach "
                                     f"{state.name} within {timeout_s} s: it is in {c408.state_name(word)}, status "
                                     f"word {'none' if word is None else f'0x{word:04X}'}. Fix: check its device "
                                     "mode 0x6042, local control and enable input, and its manual for the state")
            if waiting:
                time.sleep(POLL_S)

    def reset_faults(self, legs: Sequence[int] | None = None, fallback_mm: Sequence[float] | None = None) -> None:
        """Reset each drive in a fault state: its pattern with R clear, then with R set (the rising edge)."""
        for leg in legs or range(1, cp.LEGS + 1):
            try:
                word = self._status_since(leg, NEVER) or 0
            except NodeFault:
                word = self._status_word[leg - 1] or 0
            state = c408.state_of(word)
            deadline = time.monotonic() + 1.0
            while state == State.FAULT_REACTION and time.monotonic() < deadline:  # wait for the reaction to end
                time.sleep(POLL_S)
                state = c408.state_of(self._status_since(leg, NEVER) or 0)
            if state in c408.RESET_TO:
                for control in c408.fault_reset_words(state):
                    self.send_control(control, [leg], fallback_mm)

    def reset_watchdog_faults(self) -> list[int]:
        """At start-up: reset the drives whose fault is a lost heartbeat (0x604E = 0x8130, the previous master
        fell silent), read over SDO; returns their legs (1-based). Other faults stay: enabling names them."""
        legs, read = [], self._sdo_read
        for leg, nid in enumerate(self.drive_ids, 1):
            if read is None:  # a bank without SDO (a test's) reads nothing
                break
            state = c408.state_of(int.from_bytes(read(nid, c408.OD_STATUS_WORD, 0)[:2], "little"))
            code = int.from_bytes(read(nid, c408.OD_ERROR_CODE, 0)[:2], "little")
            if state is not None and state.fault and code == cp.EMCY_HEARTBEAT_CONSUMER:
                legs.append(leg)
        if legs:
            logger.warning("drives of legs %s faulted on a lost heartbeat before this session (0x604E = 0x%04X): "
                           "reset", legs, cp.EMCY_HEARTBEAT_CONSUMER)
            self.reset_faults(legs)
        return legs

    def wait_state(self, state: State, timeout_s: float, legs: Sequence[int] | None = None) -> None:
        """Wait until the status TPDOs of `legs` (1-based, default all) report `state`; NodeFault for a fault
        state reported during the wait (unless one is awaited), NodeStateError on timeout."""
        chosen = list(legs or range(1, cp.LEGS + 1))
        start_ns = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                words = {leg: self._status_word[leg - 1] for leg in chosen}
                states = {leg: None if w is None else c408.state_of(w) for leg, w in words.items()}
                if all(s == state for s in states.values()):
                    return
                remaining = deadline - time.monotonic()
                faulted = [leg for leg, s in states.items() if s is not None and s.fault and (
                    remaining <= 0 or self._status_ns[leg - 1] >= start_ns)]
                if not state.fault and faulted:
                    leg = faulted[0]
                    raise NodeFault(self.drive_ids[leg - 1], f"drive of leg {leg} is in "
                                    f"{c408.state_name(words[leg])}; read "
                                    "health() for its EMCY, fix the cause and reset the fault")
                if remaining <= 0:
                    names = ", ".join(f"leg {leg}: {c408.state_name(words[leg])}" for leg in chosen
                                      if states[leg] != state)
                    raise NodeStateError(f"drives did not report {state.name} within {timeout_s} s ({names}); "
                                         "are they OPERATIONAL with their status TPDO configured?")
                self._cond.wait(remaining)

