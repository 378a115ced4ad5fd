"""A CiA 408 hydraulic axis controller of the outside rig, from the profile's facts (shared/reference/cia408.md).

Control word 0x6040 bits D (enable), H (hold), M (device mode active), R (fault reset on a rising edge); the status
word 0x6041's low nibble is the state: NOT_READY 0000, INIT 1000, DISABLED 1001, HOLD 1011, ACTIVE 1111,
FAULT_DISABLED 0001, FAULT_HOLD 0011, FAULT_REACTION 0111. The device passes every step between its state and the
one the control word asks for; ACTIVE only with device mode 0x6042 = 1 (set-point via the bus), else it stays in
HOLD. In ACTIVE with control mode 0x6043 = 9 the axis follows 0x6600:1 (µm, clamped to 0x6621:1..0x6620:1, status
bit 10 while clamped); in HOLD and FAULT_HOLD it holds 0x6614:1; otherwise its valve is fail-safe (closed: the leg
stays). The consumer heartbeat 0x1016:1 (producer in bits 23..16, ms in 15..0) is watched from the first beat on;
a lost one is error 0x8130 in 0x604E and an EMCY, FAULT_REACTION for 20 ms, then FAULT_HOLD, and what 0x1029:1
says for NMT (0 pre-operational, 1 no change, 2 stopped). A reset is the fault's pattern, then with R set, once
the heartbeat is back.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import canopen

from tests.outside_rig.device import Device
from tests.outside_rig.plant import Plant

D, H, M, R = 0x1, 0x2, 0x4, 0x8
NOT_READY, INIT, DISABLED, HOLD, ACTIVE = 0b0000, 0b1000, 0b1001, 0b1011, 0b1111
FAULT_DISABLED, FAULT_HOLD, FAULT_REACTION = 0b0001, 0b0011, 0b0111
LIMIT_BIT = 0x0400
HEARTBEAT_LOST = 0x8130
REACTION_S = 0.02
AXIS_POSITION = 9


def requested(control: int) -> int:
    """The state of the chain a control word asks for."""
    if not control & D:
        return INIT
    if not control & H:
        return DISABLED
    return ACTIVE if control & M else HOLD


class AxisDrive(Device):
    """One leg's drive on `plant` (leg 0-based); see the module docstring."""

    def __init__(self, network: canopen.Network, node_id: int, eds: Path, plant: Plant, leg: int) -> None:
        super().__init__(network, node_id, eds)
        self.plant, self.leg = plant, leg
        self.live.update({(0x6041, 0): self.status_word, (0x604E, 0): lambda: self.error_code,
                          (0x6601, 1): self._actual_um})
        self._watched: int | None = None
        self.reset_application()

    def reset_application(self) -> None:
        self.state = NOT_READY
        self.control = 0
        self.error_code = 0
        self.limited = False
        self._reaction_ends = 0.0
        self.mirror = {key: self.value(*key) for key in ((0x6042, 0), (0x6043, 0), (0x6600, 1), (0x6614, 1),
                                                         (0x6620, 1), (0x6621, 1), (0x1029, 1))}
        self._watch(0)

    def boot(self) -> None:
        super().boot()
        with self.lock:
            if self.state == NOT_READY:
                self.state = INIT  # the device's own initialisation is done
            self._retarget()

    # --- the device's values -----------------------------------------------------------------------------------

    def status_word(self) -> int:
        return self.state | (LIMIT_BIT if self.limited else 0)

    def _actual_um(self) -> int:
        return round(float(self.plant.readings()[self.leg]) * 1000.0)

    def written(self, index: int, subindex: int, value: Any) -> None:
        if (index, subindex) in self.mirror:
            self.mirror[index, subindex] = value
        if index == 0x6040:
            self._control(int(value))
        elif index == 0x1016 and subindex == 1:
            self._watch(int(value))
        elif index == 0x6042 and value != 1 and self.state == ACTIVE:
            self.state = HOLD  # the bus no longer gives the set-point
        self._retarget()

    # --- state machine -----------------------------------------------------------------------------------------

    def _control(self, control: int) -> None:
        edge = bool(control & R and not self.control & R)
        self.control = control
        if self.state in (FAULT_DISABLED, FAULT_HOLD):
            if not edge or not self._heartbeat_ok():
                return
            self.state = HOLD if self.state == FAULT_HOLD else DISABLED
            self.error_code = 0
            self.node.emcy.send(0x0000, 0x00)  # error reset
        if self.state == FAULT_REACTION:
            return
        target = requested(control)
        if target == ACTIVE and self.mirror[0x6042, 0] != 1:
            target = HOLD
        self.state = target  # every step between is passed on the way

    def _retarget(self) -> None:
        low, high = self.mirror[0x6621, 1], self.mirror[0x6620, 1]
        target_um: int | None = None
        if self.state == ACTIVE and self.mirror[0x6043, 0] == AXIS_POSITION:
            target_um = self.mirror[0x6600, 1]
        elif self.state in (HOLD, FAULT_HOLD):
            target_um = self.mirror[0x6614, 1]
        if target_um is None:
            self.limited = False
            self.plant.set_target(self.leg, None)
            return
        clamped = min(max(target_um, low), high)
        self.limited = clamped != target_um
        self.plant.set_target(self.leg, clamped / 1000.0)

    def fault(self, code: int) -> None:
        """A fault: the error code, an EMCY, the reaction, then FAULT_HOLD (the hold set-point)."""
        if self.state in (FAULT_DISABLED, FAULT_HOLD, FAULT_REACTION):
            return
        self.error_code = code
        self.state = FAULT_REACTION
        self._reaction_ends = time.monotonic() + REACTION_S
        self.plant.set_target(self.leg, None)
        self.node.emcy.send(code, 0x11)  # error register: generic and communication
        behaviour = self.mirror[0x1029, 1]
        if behaviour in (0, 2):
            self.node.nmt.send_command(0x80 if behaviour == 0 else 0x02)

    # --- heartbeat consumer ------------------------------------------------------------------------------------

    def _watch(self, value: int) -> None:
        if self._watched is not None:
            self.network.unsubscribe(0x700 + self._watched, self._on_beat)
        producer, ms = (value >> 16) & 0x7F, value & 0xFFFF
        self._watched = producer if producer and ms else None
        self._timeout_s = ms / 1000.0
        self._last_beat: float | None = None  # monitoring starts with the first beat
        if self._watched is not None:
            self.network.subscribe(0x700 + self._watched, self._on_beat)

    def _on_beat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._last_beat = time.monotonic()

    def _heartbeat_ok(self) -> bool:
        return self._watched is None or (self._last_beat is not None
                                         and time.monotonic() - self._last_beat <= self._timeout_s)

    def tick(self, now: float) -> None:
        super().tick(now)
        with self.lock:
            if self._last_beat is not None and now - self._last_beat > self._timeout_s:
                self._last_beat = None
                self.fault(HEARTBEAT_LOST)
            if self.state == FAULT_REACTION and now >= self._reaction_ends:
                self.state = FAULT_HOLD
                self._retarget()
