"""`DriveBank`: the six servo-valve drives on the host: set-points, control words and reported drive states.

Set-points go out as one batch per cycle (`BusNetwork.send_messages`); control words one frame per drive.
The state of each drive is what the status word (0x6041) of its last status TPDO said.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from drivers.can import BusNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.encoders import NEVER
from drivers.errors import NodeFault, NodeStateError, ProtocolError


class DriveBank:
    """Set-points, control words and the last status of each drive; see the module docstring."""

    def __init__(self, network: BusNetwork, drive_ids: Sequence[int]) -> None:
        self._network = network
        self.drive_ids = tuple(drive_ids)
        self._cond = threading.Condition()
        self._status_word: list[int | None] = [None] * cp.LEGS
        self._status_ns = [NEVER] * cp.LEGS
        self._leg = {cp.TPDO1_BASE + nid: i for i, nid in enumerate(self.drive_ids)}
        self._control_ids = [cp.RPDO2_BASE + nid for nid in self.drive_ids]
        self._setpoint_ids = [cp.RPDO1_BASE + nid for nid in self.drive_ids]
        for can_id in self._leg:
            network.subscribe(can_id, self._on_drive_status)

    def _on_drive_status(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._leg[can_id]
        try:
            word, _actual = cp.decode_drive_status(data)
        except cp.FrameError as exc:
            raise ProtocolError(f"drive of leg {leg + 1}: {exc}; check its TPDO1 mapping (0x1A00)") from exc
        with self._cond:
            self._status_word[leg] = word
            self._status_ns[leg] = now
            self._cond.notify_all()

    def send_setpoints(self, readings_mm: ArrayLike) -> None:
        """Send six position set-points in sensor-reading mm (drives follow them only when ACTIVE)."""
        values = np.asarray(readings_mm, dtype=np.float64)
        if values.shape != (cp.LEGS,) or not np.all(np.isfinite(values)):
            raise ValueError(f"send_setpoints needs six finite readings in mm, got {values!r}")
        frames = [cp.encode_setpoint(float(v)) for v in values]  # all encoded before any is sent
        self._network.send_messages(list(zip(self._setpoint_ids, frames, strict=True)))

    def send_control(self, control_word: int, legs: Sequence[int] | None = None) -> None:
        """Send a control word to the drives of `legs` (1-based; default all six)."""
        data = cp.encode_control(control_word)
        for leg in legs or range(1, cp.LEGS + 1):
            self._network.send_message(self._control_ids[leg - 1], data)

    def status_words(self) -> list[int | None]:
        """The last status word of each drive (None before its first status TPDO)."""
        with self._cond:
            return list(self._status_word)

    def states(self) -> list[cp.DriveState | None]:
        """The last reported state of each of the six drives (None before its first status TPDO)."""
        with self._cond:
            return [self._state_locked(leg) for leg in range(1, cp.LEGS + 1)]

    def wait_state(self, state: cp.DriveState, timeout_s: float, legs: Sequence[int] | None = None) -> None:
        """Wait until the drives of `legs` (1-based, default all) report `state`.

        NodeFault if one of them is in FAULT (unless FAULT is awaited), NodeStateError on timeout.
        """
        chosen = list(legs or range(1, cp.LEGS + 1))
        start_ns = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                states = {leg: self._state_locked(leg) for leg in chosen}
                if all(s == state for s in states.values()):
                    return
                remaining = deadline - time.monotonic()
                # a FAULT reported during the wait ends it at once; an older one may still be reset
                faulted = [leg for leg, s in states.items() if s == cp.DriveState.FAULT and (
                    remaining <= 0 or self._status_ns[leg - 1] >= start_ns)]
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

    def _state_locked(self, leg: int) -> cp.DriveState | None:
        word = self._status_word[leg - 1]
        return None if word is None else cp.status_state(word)
