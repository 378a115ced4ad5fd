"""The follow datagrams (docs/follow.md): the pose sample a sender streams, and the feedback of every cycle.

Little-endian, fixed size, one per UDP datagram:
- sample "STWP", 64 bytes: u32 magic, u32 sequence, f64 sender time (s), f64 x, y, z (mm), roll, pitch, yaw (deg);
- feedback "STWM", 72 bytes: u32 magic, u32 cycle sequence, f64 time (s, the controller's monotonic clock),
  f64 x, y, z (mm), roll, pitch, yaw (deg) of the measured pose (NaN before the first), u32 state code,
  u32 sequence of the sample followed (0xFFFFFFFF before the first).
The magic is the four ASCII letters in wire order (as a little-endian u32: 0x50575453 and 0x4D575453).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

SAMPLE_MAGIC = b"STWP"
FEEDBACK_MAGIC = b"STWM"
SAMPLE = struct.Struct("<4sId6d")
FEEDBACK = struct.Struct("<4sId6dII")
SEQUENCE_MODULUS = 1 << 32
NO_SEQUENCE = 0xFFFFFFFF


class DatagramError(ValueError):
    """A datagram that is not a valid sample: wrong size or magic, or values that are not finite."""


@dataclass(frozen=True)
class PoseDatagram:
    """A decoded sample: sequence, sender time (s), pose (mm, deg), as on the wire."""

    sequence: int
    sender_time_s: float
    pose_mm_deg: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class FeedbackDatagram:
    """A decoded feedback: cycle, time (s), measured pose (mm, deg), state code, sequence followed."""

    cycle: int
    time_s: float
    pose_mm_deg: tuple[float, float, float, float, float, float]
    state: int
    followed: int


def decode_sample(data: bytes) -> PoseDatagram:
    """The sample in `data`; DatagramError for a wrong size, magic or a value that is not finite."""
    if len(data) != SAMPLE.size:
        raise DatagramError(f"{len(data)} bytes, a sample has {SAMPLE.size}")
    magic, sequence, sender_time, *pose = SAMPLE.unpack(data)
    if magic != SAMPLE_MAGIC:
        raise DatagramError(f"magic {magic!r}, a sample has {SAMPLE_MAGIC!r}")
    if not all(math.isfinite(v) for v in (sender_time, *pose)):
        raise DatagramError("a value is not finite")
    return PoseDatagram(sequence, sender_time, (pose[0], pose[1], pose[2], pose[3], pose[4], pose[5]))


def encode_sample(sequence: int, sender_time_s: float, pose_mm_deg: tuple[float, ...] | list[float]) -> bytes:
    """A sample datagram (sequence modulo 2**32)."""
    return SAMPLE.pack(SAMPLE_MAGIC, sequence % SEQUENCE_MODULUS, sender_time_s, *pose_mm_deg)


def encode_feedback(cycle: int, time_s: float, pose_mm_deg: tuple[float, ...] | list[float], state: int,
                    followed: int) -> bytes:
    """A feedback datagram; `followed` < 0 is sent as 0xFFFFFFFF (no sample yet)."""
    return FEEDBACK.pack(FEEDBACK_MAGIC, cycle % SEQUENCE_MODULUS, time_s, *pose_mm_deg, state,
                         NO_SEQUENCE if followed < 0 else followed % SEQUENCE_MODULUS)


def decode_feedback(data: bytes) -> FeedbackDatagram:
    """The feedback in `data`; DatagramError for a wrong size or magic."""
    if len(data) != FEEDBACK.size:
        raise DatagramError(f"{len(data)} bytes, a feedback has {FEEDBACK.size}")
    magic, cycle, time_s, *rest = FEEDBACK.unpack(data)
    if magic != FEEDBACK_MAGIC:
        raise DatagramError(f"magic {magic!r}, a feedback has {FEEDBACK_MAGIC!r}")
    pose, state, followed = rest[:6], rest[6], rest[7]
    return FeedbackDatagram(cycle, time_s, (pose[0], pose[1], pose[2], pose[3], pose[4], pose[5]), state, followed)


def is_newer(sequence: int, last: int | None) -> bool:
    """Whether `sequence` comes after `last` (serial-number arithmetic modulo 2**32: the counter may wrap)."""
    if last is None:
        return True
    ahead = (sequence - last) % SEQUENCE_MODULUS
    return 0 < ahead < SEQUENCE_MODULUS // 2
