"""Reliability, the CMM line: every bad line is rejected and counted, no call blocks past its timeout, and a
silent, unplugged or jammed instrument shows as unavailable.

The far end of a real pty plays the instrument (the test writes its answers, or nothing). Every call is
timed; the longest overshoot beyond its own timeout is the figure in docs/reliability.md (measured over many
runs in benchmarks/bench_reliability.py, group `cmm_line`).
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import pytest

from drivers.cmm import CMM
from drivers.cmm import serial_protocol as proto
from drivers.errors import CMMError, CMMTimeout
from tests.transports import VirtualRig

T = TypeVar("T")
TIMEOUT_S = 0.3
BALLS = {"P1": (1.0, 2.0, 3.0), "P2": (-4.5, 5.25, 6.0), "P3": (7.0, -8.0, 9.5), "B1": (1000.0, 0.0, -0.0001)}



def answer(seq: int, balls: dict[str, tuple[float, float, float]] = BALLS) -> bytes:
    """A complete, correct answer to MEAS,seq."""
    out = proto.format_line(["ACK", str(seq)])
    for k, xyz in balls.items():
        out += proto.format_ball(proto.BallRecord(seq, k, xyz, "OK"))
    return out + proto.format_line(["END", str(seq), str(len(balls)), "OK"])


def write_all(fd: int, data: bytes) -> None:
    """Write everything to a non-blocking fd, waiting while the pty is full."""
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            select.select([], [fd], [], 0.05)


def jam_line(port: str, pause_s: float = 0.005) -> int:
    """Open `port` a second time and fill the line towards the instrument until the kernel refuses 20 writes in
    a row; returns the fd (close it to free the line)."""
    jam = os.open(port, os.O_RDWR | os.O_NONBLOCK | os.O_NOCTTY)
    refused = 0
    while refused < 20:
        try:
            os.write(jam, b"x" * 1024)
        except BlockingIOError:
            refused += 1
            time.sleep(pause_s)
    return jam


def timed(call: Callable[[], T], timeout_s: float = TIMEOUT_S) -> tuple[T | BaseException, float]:
    """The call's result or exception, and how long it blocked beyond `timeout_s` (s, may be negative)."""
    start = time.monotonic()
    try:
        result: T | BaseException = call()
    except Exception as error:
        result = error
    return result, time.monotonic() - start - timeout_s


def assert_bounded(overshoot_s: float) -> None:
    """No hang: the call came back close to its deadline (1 s allowance for a loaded 2-core machine)."""
    assert overshoot_s < 1.0, f"blocked {overshoot_s:.3f} s beyond its timeout"


BAD_LINES: dict[str, tuple[bytes, str]] = {
    "partial line": (b"$BALL,1,P1,1.0000\r\n", "partial"),
    "garbage bytes": (b"\x00\xff\xfe garbage \x81\r\n", "garbage"),
    "bad checksum": (proto.format_ball(proto.BallRecord(1, "P1", (1.0, 2.0, 3.0), "OK")).replace(b"2.0000",
                                                                                                   b"2.0001"),
                     "checksum"),
    "malformed field": (proto.format_line(["BALL", "1", "Q7", "1", "2", "3", "OK"]), "malformed"),
    "no terminator": (b"$BALL,1,P1,1.0000,2.0000" + answer(1)[:0], "garbage"),
}


@pytest.mark.parametrize("case", list(BAD_LINES))
def test_a_bad_line_in_an_answer_is_rejected_counted_and_the_measurement_retried(
        pty: tuple[int, str], case: str) -> None:
    master, port = pty
    raw, reason = BAD_LINES[case]
    with CMM(port, timeout_s=TIMEOUT_S, retries=1) as cmm:
        first = answer(1)
        k = first.index(b"$BALL")  # the bad line replaces the first ball line of measurement 1
        end = first.index(b"\n", k) + 1
        write_all(master, first[:k] + raw + first[end:] + answer(2))
        result, overshoot = timed(cmm.measure)
    assert not isinstance(result, BaseException), result
    assert result.seq == 2 and sorted(result.balls) == sorted(BALLS)
    np.testing.assert_array_equal(result.balls["P2"], BALLS["P2"])
    assert cmm.rejected[reason] >= 1 and cmm.rejected_total >= 1, dict(cmm.rejected)
    assert cmm.available
    assert_bounded(overshoot)


def test_a_one_megabyte_line_is_dropped_in_bounded_memory(pty: tuple[int, str]) -> None:
    master, port = pty
    with CMM(port, timeout_s=5.0) as cmm:
        writer = threading.Thread(target=write_all, args=(master, b"$" + b"7" * (1 << 20) + b"\r\n" + answer(1)),
                                  name="sim-cmm-writer", daemon=True)
        writer.start()
        result, overshoot = timed(cmm.measure, 5.0)
        writer.join(5.0)
        assert len(cmm._buf) <= 2 * proto.MAX_LINE + 4096  # never holds the whole line
    assert not isinstance(result, BaseException), result
    assert sorted(result.balls) == sorted(BALLS) and cmm.rejected == {"too_long": 1}
    assert_bounded(overshoot)


def test_a_silent_instrument_times_out_on_time_and_shows_as_unavailable(pty: tuple[int, str]) -> None:
    _master, port = pty
    with CMM(port, timeout_s=TIMEOUT_S, retries=0) as cmm:
        result, overshoot = timed(cmm.measure)
        assert isinstance(result, CMMTimeout) and "not finished within 0.3 s" in str(result)
        assert not cmm.available and "not finished" in cmm.unavailable_reason
        idn, overshoot_idn = timed(cmm.identify)
        assert isinstance(idn, CMMTimeout)
    assert_bounded(max(overshoot, overshoot_idn))


def test_a_line_without_terminator_then_silence_times_out(pty: tuple[int, str]) -> None:
    master, port = pty
    with CMM(port, timeout_s=TIMEOUT_S, retries=0) as cmm:
        write_all(master, proto.format_line(["ACK", "1"]) + b"$BALL,1,P1,1.0000,2.0000,3.0000,OK*")
        result, overshoot = timed(cmm.measure)
    assert isinstance(result, CMMTimeout) and "0 ball lines so far" in str(result)
    assert_bounded(overshoot)


def test_an_instrument_unplugged_mid_measurement_raises_and_shows_as_unavailable(pty: tuple[int, str]) -> None:
    master, port = pty
    with CMM(port, timeout_s=2.0, retries=0) as cmm:
        first = answer(1)
        write_all(master, first[:first.index(b"$BALL", first.index(b"$BALL") + 1)])  # ACK and one ball line
        closer = threading.Timer(0.1, os.close, args=(master,))
        closer.start()
        result, overshoot = timed(cmm.measure, 2.0)
        closer.join()
        assert isinstance(result, CMMError) and "reading the CMM port failed" in str(result)
        assert not cmm.available and "port failed" in cmm.unavailable_reason
    assert_bounded(overshoot)


def test_an_instrument_that_stops_reading_cannot_block_the_trigger(pty: tuple[int, str]) -> None:
    master, port = pty
    with CMM(port, timeout_s=TIMEOUT_S, retries=0) as cmm:
        jam = jam_line(port)
        try:
            result, overshoot = timed(cmm.measure)
        finally:
            os.close(jam)
        assert isinstance(result, CMMError) and "writing to the CMM port failed" in str(result), result
        assert not cmm.available and "reading its line" in cmm.unavailable_reason
        while True:  # the instrument reads again and answers: available again
            try:
                os.read(master, 65536)
            except BlockingIOError:
                break
        write_all(master, answer(2))
        assert len(cmm.measure().balls) == len(BALLS) and cmm.available
    assert_bounded(overshoot)


def test_faults_of_the_simulated_cmm_are_rejected_counted_and_retried() -> None:
    rig = VirtualRig(channel="rel-cmm")
    try:
        with CMM(rig.endpoints["cmm_port"], timeout_s=2.0, retries=2) as cmm:
            rig.call("cmm_fault", corrupt=1, truncate=1, garbage=2, overlong=1)
            m = cmm.measure()
            assert len(m.balls) == len(rig.endpoints["ball_ids"])
            assert dict(cmm.rejected) == {"checksum": 1, "partial": 1, "garbage": 2, "too_long": 1}
            rig.call("cmm_fault", delay_s=1.0)
            result, overshoot = timed(lambda: cmm.measure(timeout_s=0.3), 0.3)
            assert isinstance(result, CMMTimeout) and not cmm.available
            assert_bounded(overshoot)
            rig.call("clear_faults")
            time.sleep(1.0)  # the delayed answer arrives and is dropped as stale
            assert len(cmm.measure().balls) == len(rig.endpoints["ball_ids"]) and cmm.available
            assert cmm.rejected["stale"] >= 1
    finally:
        rig.close()
