"""The leg CAN protocol: node ids, COB-IDs, PDO layouts, resolution, frame codecs and the bus-load figure.

Shared by the drivers (host side) and the sim backend (device side); pure functions, no I/O.
See docs/can-protocol.md for the rationale and the bus-load computation.

- Encoders (CiA 406-style linear encoders): node ids 1..6 for legs 1..6. TPDO1 (0x180 + id), sent on every
  SYNC, 5 bytes: position value 0x6004 (INTEGER32, counts of RESOLUTION_MM) + status byte 0x2101
  (bits 0-3 measurement counter, bit 4 alarm, bit 5 warning, bit 6 out of range).
- Drives (CiA 408-style servo-valve axis drives): node ids 0x11..0x16 for legs 1..6.
  RPDO1 (0x200 + id), 4 bytes: position set-point 0x6300 (INTEGER32 counts, sensor-reading mm), acted on at once.
  RPDO2 (0x300 + id), 2 bytes: control word 0x6040, sent when it changes.
  TPDO1 (0x180 + id), 6 bytes: status word 0x6041 (UNSIGNED16) + actual value 0x6301 (INTEGER32 counts),
  sent on every DRIVE_STATUS_EVERY-th SYNC and at once when the status word changes.
- NMT 0x000, SYNC 0x080 (no data), EMCY 0x080 + id, SDO 0x600/0x580 + id, heartbeat 0x700 + id (100 ms).
- The controller is node CONTROLLER_NODE_ID (0x7F) for its own heartbeat (0x77F, state OPERATIONAL); each drive
  consumes it (0x1016:1, CiA 301 layout) and, when it stops, goes to HOLD at its actual position and sets
  status bit 8 (SW_WATCHDOG) until the next control word (docs/can-protocol.md, "Drive watchdog").
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

from drivers.errors import FrameError as FrameError  # raised by the codecs below

LEGS = 6
ENCODER_NODE_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
DRIVE_NODE_IDS: tuple[int, ...] = (0x11, 0x12, 0x13, 0x14, 0x15, 0x16)

BITRATE = 1_000_000
CYCLE_HZ = 500.0
HEARTBEAT_MS = 100
CONTROLLER_NODE_ID = 0x7F  # the host's own heartbeat producer: highest id, lowest-priority heartbeat (0x77F)
DRIVE_STATUS_EVERY = 10  # drive TPDO1 on every 10th SYNC (50 Hz at 500 Hz)

RESOLUTION_MM = 1e-4  # one count = 0.1 µm, for positions and set-points
COUNTS_PER_MM = 10_000
POSITION_MIN = -(2**31)
POSITION_MAX = 2**31 - 1

# COB-ID bases (function codes), CiA 301 pre-defined connection set
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
RPDO2_BASE = 0x300
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700

# object indices
OD_POSITION_VALUE = 0x6004
OD_ENCODER_STATUS = 0x2101
OD_ALARMS = 0x6503
OD_WARNINGS = 0x6505
OD_MEASURING_STEP = 0x6005
OD_CONTROL_WORD = 0x6040
OD_STATUS_WORD = 0x6041
OD_SETPOINT = 0x6300
OD_ACTUAL_VALUE = 0x6301
OD_FOLLOWING_LIMIT = 0x6302
OD_HEARTBEAT_TIME = 0x1017
OD_CONSUMER_HEARTBEAT = 0x1016  # sub 1: bits 16-23 producer node id, bits 0-15 time ms (0 = off)
OD_DEVICE_NAME = 0x1008

# encoder status byte
ENC_COUNTER_MASK = 0x0F
ENC_ALARM = 0x10
ENC_WARNING = 0x20
ENC_OUT_OF_RANGE = 0x40

# drive control word (0x6040)
CW_ENABLE = 0x0001  # hydraulics on, hold position (Disabled -> Hold)
CW_ACTIVE = 0x0002  # follow the set-point (Hold -> Active); needs CW_ENABLE
CW_RESET_FAULT = 0x0008  # rising edge clears a fault (Fault -> Disabled)
CONTROL_DISABLE = 0x0000
CONTROL_HOLD = CW_ENABLE
CONTROL_ACTIVE = CW_ENABLE | CW_ACTIVE
CONTROL_RESET = CW_RESET_FAULT

# drive status word (0x6041): bits 0-2 state, then flags
SW_STATE_MASK = 0x0007
SW_AT_LIMIT = 0x0010  # set-point clamped to the stroke, or leg at an end stop
SW_IN_POSITION = 0x0020  # |set-point - actual| < in-position window
SW_FOLLOWING_ERROR = 0x0040
SW_WATCHDOG = 0x0100  # controller heartbeat lost: the drive went to HOLD by itself; cleared by a control word


class DriveState(IntEnum):
    """Device state of a leg drive, bits 0-2 of the status word."""

    NOT_READY = 0
    DISABLED = 1
    HOLD = 2
    ACTIVE = 3
    FAULT = 7


class NMTState(IntEnum):
    """NMT state as carried by a heartbeat (CiA 301)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NMTCommand(IntEnum):
    """NMT command specifiers (first byte of a frame on COB-ID 0)."""

    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


# EMCY error codes used by the devices (CiA 301 / 406 / 408 groups)
EMCY_RESET = 0x0000
EMCY_POSITION_SENSOR = 0x7305  # encoder: measuring chain fault
EMCY_FOLLOWING_ERROR = 0x8611  # drive: following error above limit
EMCY_HEARTBEAT_CONSUMER = 0x8130
EMCY_GENERIC = 0x1000

_ENC = struct.Struct("<iB")
_SETPOINT = struct.Struct("<i")
_CONTROL = struct.Struct("<H")
_DRIVE_STATUS = struct.Struct("<Hi")
_EMCY = struct.Struct("<HB5s")


def encoder_tpdo_id(leg: int) -> int:
    """COB-ID of the TPDO1 of the encoder of leg `leg` (0-based)."""
    return TPDO1_BASE + ENCODER_NODE_IDS[leg]


def drive_setpoint_id(leg: int) -> int:
    """COB-ID of the set-point RPDO1 of the drive of leg `leg` (0-based)."""
    return RPDO1_BASE + DRIVE_NODE_IDS[leg]


def drive_control_id(leg: int) -> int:
    """COB-ID of the control-word RPDO2 of the drive of leg `leg` (0-based)."""
    return RPDO2_BASE + DRIVE_NODE_IDS[leg]


def drive_status_id(leg: int) -> int:
    """COB-ID of the status TPDO1 of the drive of leg `leg` (0-based)."""
    return TPDO1_BASE + DRIVE_NODE_IDS[leg]


def all_node_ids() -> tuple[int, ...]:
    """The twelve node ids: six encoders, then six drives."""
    return ENCODER_NODE_IDS + DRIVE_NODE_IDS


def mm_to_counts(mm: float) -> int:
    """A position in mm as INTEGER32 counts of 0.1 µm; raises FrameError outside the INTEGER32 range."""
    counts = round(mm * COUNTS_PER_MM)
    if not POSITION_MIN <= counts <= POSITION_MAX:
        raise FrameError(f"position {mm!r} mm does not fit INTEGER32 counts of {RESOLUTION_MM} mm")
    return counts


def counts_to_mm(counts: int) -> float:
    """INTEGER32 counts of 0.1 µm as mm."""
    return counts / COUNTS_PER_MM


def encode_encoder_tpdo(position_mm: float, status: int) -> bytes:
    """Encoder TPDO1 payload (5 bytes) from a position in mm and the status byte."""
    return _ENC.pack(mm_to_counts(position_mm), status & 0xFF)


def decode_encoder_tpdo(data: bytes | bytearray) -> tuple[float, int]:
    """(position mm, status byte) from an encoder TPDO1 payload; FrameError if it is not 5 bytes."""
    if len(data) != _ENC.size:
        raise FrameError(f"encoder TPDO must have {_ENC.size} data bytes, got {len(data)}")
    counts, status = _ENC.unpack(data)
    return counts / COUNTS_PER_MM, status


def encode_setpoint(position_mm: float) -> bytes:
    """Drive RPDO1 payload (4 bytes): set-point in sensor-reading mm."""
    return _SETPOINT.pack(mm_to_counts(position_mm))


def decode_setpoint(data: bytes | bytearray) -> float:
    """Set-point in mm from a drive RPDO1 payload; FrameError if it is not 4 bytes."""
    if len(data) != _SETPOINT.size:
        raise FrameError(f"set-point RPDO must have {_SETPOINT.size} data bytes, got {len(data)}")
    return _SETPOINT.unpack(data)[0] / COUNTS_PER_MM


def encode_control(control_word: int) -> bytes:
    """Drive RPDO2 payload (2 bytes): the control word."""
    return _CONTROL.pack(control_word & 0xFFFF)


def decode_control(data: bytes | bytearray) -> int:
    """Control word from a drive RPDO2 payload; FrameError if it is not 2 bytes."""
    if len(data) != _CONTROL.size:
        raise FrameError(f"control-word RPDO must have {_CONTROL.size} data bytes, got {len(data)}")
    return int(_CONTROL.unpack(data)[0])


def encode_drive_status(status_word: int, actual_mm: float) -> bytes:
    """Drive TPDO1 payload (6 bytes): status word and actual value in mm."""
    return _DRIVE_STATUS.pack(status_word & 0xFFFF, mm_to_counts(actual_mm))


def decode_drive_status(data: bytes | bytearray) -> tuple[int, float]:
    """(status word, actual value mm) from a drive TPDO1 payload; FrameError if it is not 6 bytes."""
    if len(data) != _DRIVE_STATUS.size:
        raise FrameError(f"drive status TPDO must have {_DRIVE_STATUS.size} data bytes, got {len(data)}")
    word, counts = _DRIVE_STATUS.unpack(data)
    return word, counts / COUNTS_PER_MM


def status_state(status_word: int) -> DriveState:
    """The DriveState in bits 0-2 of a status word (unknown codes read as FAULT)."""
    try:
        return DriveState(status_word & SW_STATE_MASK)
    except ValueError:
        return DriveState.FAULT


@dataclass(frozen=True)
class Emcy:
    """One emergency message: error code, error register, 5 manufacturer bytes."""

    code: int
    register: int
    data: bytes = b"\x00" * 5


def encode_emcy(emcy: Emcy) -> bytes:
    """EMCY payload (8 bytes)."""
    return _EMCY.pack(emcy.code, emcy.register, emcy.data[:5].ljust(5, b"\x00"))


def decode_emcy(data: bytes | bytearray) -> Emcy:
    """Emcy from an EMCY payload; FrameError if it is not 8 bytes."""
    if len(data) != _EMCY.size:
        raise FrameError(f"EMCY must have {_EMCY.size} data bytes, got {len(data)}")
    code, register, extra = _EMCY.unpack(data)
    return Emcy(code, register, bytes(extra))


def encode_nmt(command: int, node_id: int = 0) -> bytes:
    """NMT payload (2 bytes); node_id 0 addresses all nodes."""
    return bytes((command & 0xFF, node_id & 0x7F))


def encode_consumer_heartbeat(node_id: int, time_ms: int) -> int:
    """The UNSIGNED32 of a consumer heartbeat entry (0x1016:n): producer node id, time in ms (0 = off)."""
    if not 1 <= node_id <= 0x7F or not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"consumer heartbeat needs node id 1..127 and time 0..65535 ms, got {node_id}, {time_ms}")
    return (node_id << 16) | time_ms


def decode_consumer_heartbeat(value: int) -> tuple[int, int]:
    """(producer node id, time ms) from a consumer heartbeat entry (0x1016:n)."""
    return (value >> 16) & 0xFF, value & 0xFFFF


def frame_bits(dlc: int, worst_case_stuffing: bool = True) -> int:
    """Bits on the wire of a classic CAN frame with an 11-bit id and `dlc` data bytes, incl. 3-bit intermission."""
    bits = 47 + 8 * dlc
    if worst_case_stuffing:
        bits += (34 + 8 * dlc - 1) // 4  # stuff bits over SOF..CRC
    return bits


def cycle_frames(drive_status_every: int = DRIVE_STATUS_EVERY) -> list[tuple[int, float]]:
    """(dlc, frames per cycle) of one control cycle: SYNC, 6 encoder TPDOs, 6 set-points, drive status."""
    return [(0, 1.0), (5, float(LEGS)), (4, float(LEGS)), (6, LEGS / drive_status_every)]


def bus_load(cycle_hz: float = CYCLE_HZ, bitrate: int = BITRATE, heartbeat_ms: int = HEARTBEAT_MS,
             drive_status_every: int = DRIVE_STATUS_EVERY, worst_case_stuffing: bool = True) -> float:
    """Fraction of the bus time used at `cycle_hz` (0..1): cyclic PDOs plus the twelve heartbeats."""
    per_cycle = sum(n * frame_bits(dlc, worst_case_stuffing) for dlc, n in cycle_frames(drive_status_every))
    heartbeat_bits = 2 * LEGS * frame_bits(1, worst_case_stuffing) * (1000.0 / heartbeat_ms)
    return (per_cycle * cycle_hz + heartbeat_bits) / bitrate


def eds_path(device: str) -> Path:
    """Path of the shipped EDS file of `device`: "encoder" or "drive"."""
    if device not in ("encoder", "drive"):
        raise ValueError(f"unknown device {device!r}; choose 'encoder' or 'drive'")
    return Path(__file__).resolve().parent / "eds" / f"leg_{device}.eds"
