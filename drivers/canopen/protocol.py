"""The leg CAN protocol: node ids, COB-IDs, PDO layouts, resolution, frame codecs and the bus-load figure.

Shared by the drivers (host side) and the sim backend (device side); pure functions, no I/O.
See docs/can-protocol.md for the rationale and the bus-load computation.

- Encoders (CiA 406-style linear encoders): node ids 1..6 for legs 1..6. TPDO1 (0x180 + id), sent on every
  SYNC, 5 bytes: position value 0x6004 (INTEGER32, counts of RESOLUTION_MM) + status byte 0x2101
  (bits 0-3 measurement counter, bit 4 alarm, bit 5 warning, bit 6 out of range).
- Drives: CiA 408 hydraulic axis controllers, node ids 0x11..0x16 for legs 1..6, in the layout of their own
  device file (drivers.canopen.cia408 has the profile's state machine, drivers.canopen.drive_layout the PDOs:
  by default RPDO1 = control word 0x6040 + axis position set-point 0x6600:1, TPDO1 = status word 0x6041 +
  actual position 0x6601:1, on every DRIVE_STATUS_EVERY-th SYNC once the start-up has configured it).
- NMT 0x000, SYNC 0x080 (no data), EMCY 0x080 + id, SDO 0x600/0x580 + id, heartbeat 0x700 + id (100 ms).
- The controller is node CONTROLLER_NODE_ID (0x7F) for its own heartbeat (0x77F, state OPERATIONAL); each drive
  consumes it (0x1016:1, CiA 301 layout) and, when it stops, faults (EMCY 0x8130) to its fail-safe state
  (docs/can-protocol.md, "Drive watchdog").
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
CYCLE_HZ = 400.0  # the default loop rate: within the 70 % bus budget on one bus (docs/can-protocol.md)
HEARTBEAT_MS = 100
CONTROLLER_NODE_ID = 0x7F  # the host's own heartbeat producer: highest id, lowest-priority heartbeat (0x77F)
DRIVE_STATUS_EVERY = 10  # drive status TPDO on every 10th SYNC (transmission type 10: 40 Hz at 400 Hz)
DRIVE_RPDO_BYTES = 6  # control word (2) + axis position set-point INTEGER32 (4)
DRIVE_STATUS_BYTES = 6  # status word (2) + actual position INTEGER32 (4)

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
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700

# object indices
OD_POSITION_VALUE = 0x6004
OD_ENCODER_STATUS = 0x2101
OD_ALARMS = 0x6503
OD_WARNINGS = 0x6505
OD_MEASURING_STEP = 0x6005
OD_HEARTBEAT_TIME = 0x1017
OD_CONSUMER_HEARTBEAT = 0x1016  # sub 1: bits 16-23 producer node id, bits 0-15 time ms (0 = off)
OD_DEVICE_NAME = 0x1008

# encoder status byte
ENC_COUNTER_MASK = 0x0F
ENC_ALARM = 0x10
ENC_WARNING = 0x20
ENC_OUT_OF_RANGE = 0x40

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
EMCY_HEARTBEAT_CONSUMER = 0x8130  # life guard or heartbeat error (a drive that lost the controller's heartbeat)
EMCY_GENERIC = 0x1000

_ENC = struct.Struct("<iB")
_EMCY = struct.Struct("<HB5s")


def encoder_tpdo_id(leg: int) -> int:
    """COB-ID of the TPDO1 of the encoder of leg `leg` (0-based)."""
    return TPDO1_BASE + ENCODER_NODE_IDS[leg]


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
    """(dlc, frames per cycle) of one control cycle: SYNC, 6 encoder TPDOs, 6 drive RPDOs (control word and
    set-point), the drives' status TPDOs."""
    return [(0, 1.0), (5, float(LEGS)), (DRIVE_RPDO_BYTES, float(LEGS)),
            (DRIVE_STATUS_BYTES, LEGS / drive_status_every)]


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
