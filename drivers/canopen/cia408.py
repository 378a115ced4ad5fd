"""CiA 408 (fluid power: proportional valves and hydraulic axes): the device state machine and the objects.

Protocol-level (shared by the host and the simulator): pure tables and functions, no I/O.
docs/can-protocol.md ("Bringing your own drives") gives the sources; the device's own EDS wins over them.

Device control word 0x6040, bits 0 D (enable device), 1 H (hold enable), 2 M (device mode active), 3 R
(reset fault, acted on at a rising edge). Device status word 0x6041: the same four bits (R M H D) give the
state, read under STATE_MASK:

    NOT_READY 0000  INIT 1000  DISABLED 1001  HOLD 1011  ACTIVE 1111
    FAULT_DISABLED 0001  FAULT_HOLD 0011  FAULT_REACTION 0111

A master steps INIT -> DISABLED -> HOLD -> ACTIVE with the control words 0x08, 0x09, 0x0B, 0x0F (R kept set),
checking the status word after each; ACTIVE -> HOLD is M cleared (0x0B), HOLD -> DISABLED H cleared (0x09),
DISABLED -> INIT D cleared (0x08). A device given a word further up the chain passes through every state on
the way. A fault is reset by the fault's own pattern with R clear, then the same with R set (the rising
edge): FAULT_HOLD 0x03 then 0x0B (to HOLD), FAULT_DISABLED 0x01 then 0x09 (to DISABLED).
"""

from __future__ import annotations

from enum import IntEnum
from itertools import pairwise

# control word bits (0x6040)
CW_D = 0x0001  # enable device
CW_H = 0x0002  # hold enable
CW_M = 0x0004  # device mode active
CW_R = 0x0008  # reset fault (rising edge)
STATE_MASK = 0x000F  # status word bits R M H D
SW_LOCAL = 0x0010  # status bit 4: a local control word is in charge (Moog)
SW_RAMP = 0x0200  # bit 9: ramp running
SW_LIMIT = 0x0400  # bit 10: limit touched (set-point clamped to 0x6620/0x6621, or an end stop)
SW_DEVIATION = 0x0800  # bit 11: control deviation (following error) above its bound

# objects
OD_DEVICE_TYPE = 0x1000
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_ERROR_BEHAVIOUR = 0x1029  # sub 1, communication error: 0 pre-operational, 1 no change, 2 stopped
OD_CONTROL_WORD = 0x6040
OD_STATUS_WORD = 0x6041
OD_DEVICE_MODE = 0x6042  # INT8: 1 set-point via the bus, 2 local, 3 install, 4 reference, 5 automatic
OD_CONTROL_MODE = 0x6043  # INT8: 1 spool open loop, 2 spool closed loop, ... 9 axis position closed loop
OD_ERROR_CODE = 0x604E  # UNSIGNED16, the device's error code (0 = none)
OD_AXIS_SETPOINT = 0x6600  # record: 1 value INT32, 2 SI unit, 3 prefix
OD_AXIS_ACTUAL = 0x6601
OD_AXIS_HOLD = 0x6614  # hold set-point, used in HOLD and FAULT_HOLD
OD_AXIS_UPPER_LIMIT = 0x6620
OD_AXIS_LOWER_LIMIT = 0x6621
DEVICE_TYPE_408 = 0x0198  # low 16 bits of 0x1000
DEVICE_MODE_BUS = 1
CONTROL_MODE_AXIS_POSITION = 9
UNIT_METRE = 0x01  # CiA 303-2 SI unit code
ERROR_BEHAVIOUR_NO_CHANGE = 1

CONTROL_MODES = {1: "spool position open loop", 2: "spool position closed loop", 3: "pressure open loop",
                 4: "pressure closed loop", 5: "p/Q closed loop", 7: "axis velocity closed loop",
                 8: "axis force closed loop", 9: "axis position closed loop", 13: "flow closed loop"}


class DeviceState(IntEnum):
    """CiA 408 device states; the value is the pattern of status bits R M H D (0x6041 & STATE_MASK)."""

    NOT_READY = 0b0000
    INIT = 0b1000
    DISABLED = 0b1001
    HOLD = 0b1011
    ACTIVE = 0b1111
    FAULT_DISABLED = 0b0001
    FAULT_HOLD = 0b0011
    FAULT_REACTION = 0b0111

    @property
    def fault(self) -> bool:
        """One of the FAULT_* states."""
        return self in FAULT_STATES


FAULT_STATES = (DeviceState.FAULT_DISABLED, DeviceState.FAULT_HOLD, DeviceState.FAULT_REACTION)
# status-word pattern of each state, as canopen's p402 tables: (mask, value)
STATUS_PATTERNS: dict[DeviceState, tuple[int, int]] = {state: (STATE_MASK, int(state)) for state in DeviceState}
# the control word that asks for each state of the normal chain
CONTROL_WORDS: dict[DeviceState, int] = {
    DeviceState.INIT: CW_R,
    DeviceState.DISABLED: CW_R | CW_D,
    DeviceState.HOLD: CW_R | CW_H | CW_D,
    DeviceState.ACTIVE: CW_R | CW_M | CW_H | CW_D,
}
CHAIN = (DeviceState.INIT, DeviceState.DISABLED, DeviceState.HOLD, DeviceState.ACTIVE)
# the control word each transition of the chain takes: (from, to) -> word
TRANSITIONS: dict[tuple[DeviceState, DeviceState], int] = {(a, b): CONTROL_WORDS[b] for a, b in pairwise(CHAIN)}
TRANSITIONS.update({(b, a): CONTROL_WORDS[a] for a, b in pairwise(CHAIN)})
# where a reset of each fault state leads
RESET_TO = {DeviceState.FAULT_DISABLED: DeviceState.DISABLED, DeviceState.FAULT_HOLD: DeviceState.HOLD}


def state_of(status_word: int) -> DeviceState | None:
    """The state in a status word (None for a pattern the profile does not define)."""
    bits = status_word & STATE_MASK
    for state, (mask, value) in STATUS_PATTERNS.items():
        if bits & mask == value:
            return state
    return None


def state_name(status_word: int | None) -> str:
    """The state's name, "no status" or "UNDEFINED(0x..)"."""
    if status_word is None:
        return "no status"
    state = state_of(status_word)
    return state.name if state is not None else f"UNDEFINED(0x{status_word & STATE_MASK:X})"


def requested_state(control_word: int) -> DeviceState:
    """The state of the normal chain a control word asks for: D, D+H, D+H+M, else INIT."""
    if not control_word & CW_D:
        return DeviceState.INIT
    if not control_word & CW_H:
        return DeviceState.DISABLED
    if not control_word & CW_M:
        return DeviceState.HOLD
    return DeviceState.ACTIVE


def steps(current: DeviceState, target: DeviceState) -> list[DeviceState]:
    """The states a careful master asks for one after the other to go from `current` to `target` (both of the
    chain, or NOT_READY as INIT's start); ValueError for a fault state (reset it first)."""
    if (current not in CHAIN and current != DeviceState.NOT_READY) or target not in CHAIN:
        raise ValueError(f"no chain of steps from {current.name} to {target.name}; reset a fault first")
    start = 0 if current == DeviceState.NOT_READY else CHAIN.index(current)
    end = CHAIN.index(target)
    if start <= end:
        return list(CHAIN[start + (current != DeviceState.NOT_READY):end + 1])
    return list(reversed(CHAIN[end:start]))


def fault_reset_words(state: DeviceState) -> tuple[int, int]:
    """The two control words that reset a fault state: its pattern with R clear, then with R set."""
    if state not in RESET_TO:
        raise ValueError(f"{state.name} is not a fault state that a reset leaves")
    pattern = int(state) & (CW_M | CW_H | CW_D)
    return pattern, pattern | CW_R


def counts_per_mm(unit: int, prefix: int) -> float:
    """Counts per mm of a length in SI unit `unit` (CiA 303-2; metre only) with decimal `prefix` (-6 = µm)."""
    if unit != UNIT_METRE:
        raise ValueError(f"SI unit 0x{unit:02X} is not metre (0x01); give mm_per_count in the rig file")
    return 10.0 ** (-3 - prefix)


# SDO abort codes (CiA 301) and what they mean, for the lines that name a refused write
SDO_ABORTS = {
    0x06010000: "unsupported access to the object",
    0x06010001: "the object is write-only",
    0x06010002: "the object is read-only",
    0x06020000: "the object does not exist",
    0x06040041: "the object cannot be mapped to a PDO",
    0x06040042: "the mapped objects would exceed the PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility: a mapping fixed by the vendor",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "the sub-index does not exist",
    0x06090030: "value range of the parameter exceeded",
    0x06090031: "value of the parameter written too high",
    0x06090032: "value of the parameter written too low",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred because of local control",
    0x08000022: "data cannot be transferred in the present device state",
}
ABORT_FIXED_MAPPING = 0x06040047


def abort_meaning(code: int) -> str:
    """What an SDO abort code says (CiA 301), or "abort code 0x...." for one not in the table."""
    return SDO_ABORTS.get(code, f"abort code 0x{code:08X}")
