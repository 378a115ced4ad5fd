"""The datagrams of docs/follow.md against bytes packed by hand field by field, and the receiver's counts."""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest

from hil.follow import DatagramError, UdpStream, decode_feedback, decode_sample, encode_feedback, is_newer
from hil.loop import MotionLimits, refusal
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def sample_bytes(sequence: int, t: float, pose: list[float], magic: int = 0x50575453) -> bytes:
    """A sample as docs/follow.md lays it out: u32 magic, u32 sequence, f64 time, six f64, little-endian."""
    return (struct.pack("<I", magic) + struct.pack("<I", sequence) + struct.pack("<d", t)
            + b"".join(struct.pack("<d", v) for v in pose))


def test_a_sample_packed_by_hand_decodes_and_its_magic_reads_stwp() -> None:
    data = sample_bytes(7, 12.5, [1.0, -2.0, 1803.25, 0.5, -0.25, 1.0])
    assert len(data) == 64 and data[:4] == b"STWP"
    sample = decode_sample(data)
    assert (sample.sequence, sample.sender_time_s) == (7, 12.5)
    assert sample.pose_mm_deg == (1.0, -2.0, 1803.25, 0.5, -0.25, 1.0)


@pytest.mark.parametrize("data, why", [
    (sample_bytes(1, 0.0, [0.0] * 6)[:63], "63 bytes"),
    (sample_bytes(1, 0.0, [0.0] * 6) + b"\0", "65 bytes"),
    (sample_bytes(1, 0.0, [0.0] * 6, magic=0x4D575453), "magic b'STWM'"),
    (sample_bytes(1, 0.0, [0.0, math.nan, 0, 0, 0, 0]), "not finite"),
    (sample_bytes(1, math.inf, [0.0] * 6), "not finite"),
])
def test_a_wrong_size_magic_or_value_is_refused(data: bytes, why: str) -> None:
    with pytest.raises(DatagramError, match=why):
        decode_sample(data)


def test_the_feedback_is_laid_out_as_documented() -> None:
    data = encode_feedback(2**32 + 3, 1.5, [1, 2, 1800, 0.1, 0.2, 0.3], 16, -1)
    expected = (b"STWM" + struct.pack("<I", 3) + struct.pack("<d", 1.5)
                + b"".join(struct.pack("<d", v) for v in (1, 2, 1800, 0.1, 0.2, 0.3))
                + struct.pack("<I", 16) + struct.pack("<I", 0xFFFFFFFF))
    assert data == expected and len(data) == 72
    assert decode_feedback(expected).followed == 0xFFFFFFFF and decode_feedback(expected).state == 16


def test_sequences_are_compared_modulo_2_32() -> None:
    assert is_newer(5, 4) and not is_newer(4, 5) and not is_newer(5, 5)
    assert is_newer(0, 0xFFFFFFFF) and not is_newer(0xFFFFFFFF, 0) and is_newer(3, None)


def stream(check: bool = True) -> UdpStream:
    limits = MotionLimits()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # never bound: handle() is fed directly
    sock.close()
    return UdpStream(sock, None, (lambda pose: refusal(GEOMETRY, limits, pose)) if check else None)


HOME = [0.0, 0.0, 1800.0, 0.0, 0.0, 0.0]


def test_late_and_repeated_samples_are_dropped_and_counted() -> None:
    receiver = stream()
    for sequence in (10, 9, 10, 12, 11, 13):
        receiver.handle(sample_bytes(sequence, sequence * 0.002, HOME), sequence)
    newest = receiver.newest()
    assert newest is not None and newest.sequence == 13 and newest.arrival_ns == 13
    assert (receiver.counts.received, receiver.counts.late, receiver.counts.bad) == (6, 3, 0)


def test_bad_datagrams_are_counted_and_leave_the_newest_sample_alone() -> None:
    receiver = stream()
    receiver.handle(sample_bytes(1, 0.0, HOME), 1)
    for data in (b"", b"STWP", sample_bytes(2, 0.0, [math.nan] * 6), b"XXXX" + sample_bytes(2, 0.0, HOME)[4:]):
        receiver.handle(data, 2)
    newest = receiver.newest()
    assert newest is not None and newest.sequence == 1
    assert (receiver.counts.received, receiver.counts.bad) == (5, 4)
    np.testing.assert_allclose(newest.pose, np.array(HOME))


def test_every_sample_outside_the_workspace_or_stroke_is_counted_and_marked() -> None:
    receiver = stream()
    receiver.handle(sample_bytes(1, 0.0, [300.0, 0, 1800, 0, 0, 0]), 1)  # x beyond the box's 200 mm
    receiver.handle(sample_bytes(2, 0.0, [0.0, 0, 1800, 0, 0, 20.0]), 2)  # yaw beyond 10 degrees
    receiver.handle(sample_bytes(3, 0.0, HOME), 3)
    assert receiver.counts.outside == 2
    newest = receiver.newest()
    assert newest is not None and newest.checked and newest.refused == ""
    receiver.handle(sample_bytes(4, 0.0, [0.0, 0, 1800, 0, 0, 20.0]), 4)
    newest = receiver.newest()
    assert newest is not None and "workspace" in newest.refused and receiver.counts.outside == 3


def test_a_sender_that_starts_again_from_a_lower_sequence_is_followed_after_a_second_without_newer() -> None:
    receiver = stream()
    receiver.handle(sample_bytes(5000, 10.0, HOME), 1_000_000_000)
    receiver.handle(sample_bytes(0, 0.0, HOME), 1_500_000_000)  # within a second: late
    receiver.handle(sample_bytes(1, 0.002, HOME), 2_100_000_000)  # over a second since 5000: a new start
    receiver.handle(sample_bytes(2, 0.004, HOME), 2_102_000_000)
    newest = receiver.newest()
    assert newest is not None and newest.sequence == 2
    assert (receiver.counts.late, receiver.counts.restarts) == (1, 1)
