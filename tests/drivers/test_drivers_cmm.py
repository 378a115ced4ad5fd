"""CMM line protocol and driver, against a real pty whose far end the test writes (the device's answers)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from drivers.cmm import CMM
from drivers.cmm import serial_protocol as proto
from drivers.errors import CMMError, CMMTimeout


def answer(seq: int, balls: dict[str, tuple[float, float, float]], count: int | None = None) -> bytes:
    out = proto.format_line(["ACK", str(seq)])
    for k, xyz in balls.items():
        out += proto.format_ball(proto.BallRecord(seq, k, xyz, "OK"))
    return out + proto.format_line(["END", str(seq), str(len(balls) if count is None else count), "OK"])


BALLS = {"P1": (1.0, 2.0, 3.0), "P2": (-4.5, 5.25, 6.0), "B1": (1000.0, 0.0, -0.0001)}


def test_lines_round_trip_and_each_fault_has_its_reason() -> None:
    line = proto.format_line(["BALL", "3", "P1", "1.0000", "2.0000", "3.0000", "OK"])
    assert proto.parse_line(line) == ["BALL", "3", "P1", "1.0000", "2.0000", "3.0000", "OK"]
    assert line.endswith(b"\r\n") and line.startswith(b"$")
    cases = {
        b"\xff\xfe\r\n": "garbage",
        b"hello\r\n": "garbage",
        b"$BALL,3,P1,1.0\r\n": "partial",
        line.replace(b"P1", b"P2"): "checksum",
        b"$" + b"A" * 120 + b"*0000\r\n": "too_long",
        line[:-4] + b"\r\n": "malformed",
    }
    for raw, reason in cases.items():
        with pytest.raises(proto.LineError) as err:
            proto.parse_line(raw)
        assert err.value.reason == reason, (raw, err.value)
    with pytest.raises(proto.LineError, match="bad ball id"):
        proto.parse_ball(["BALL", "1", "X9", "1", "2", "3", "OK"])
    with pytest.raises(ValueError, match="reserves"):
        proto.format_line(["BALL", "a*b"])


def test_measure_skips_every_kind_of_bad_line(pty: tuple[int, str]) -> None:
    master, port = pty
    noise = (b"\x00\xffjunk\r\n" + b"$BALL,1,P1,1.0\r\n" + b"X" * 300 + b"\r\n"
             + proto.format_line(["BALL", "0", "P1", "9.0", "9.0", "9.0", "OK"])  # stale: another measurement
             + proto.format_line(["ACK", "1"]).replace(b"ACK", b"ACX"))
    with CMM(port, timeout_s=1.0) as cmm:  # opening the port flushes it: answer after
        os.write(master, noise + answer(1, BALLS))  # the driver's first trigger is MEAS,1
        m = cmm.measure()
    assert os.read(master, 100) == proto.format_line(["MEAS", "1"])
    assert sorted(m.balls) == ["B1", "P1", "P2"]
    np.testing.assert_array_equal(m.balls["P2"], [-4.5, 5.25, 6.0])
    assert set(m.platform_balls()) == {"P1", "P2"} and set(m.base_balls()) == {"B1"}
    assert dict(cmm.rejected) == {"garbage": 1, "partial": 1, "too_long": 1, "stale": 1, "checksum": 1}
    assert m.rejected_lines == 5 and m.duration_s >= 0


def test_lost_ball_lines_and_silence_raise_typed_errors(pty: tuple[int, str]) -> None:
    master, port = pty
    with CMM(port, timeout_s=0.2, retries=0) as cmm:
        os.write(master, answer(1, BALLS, count=4))
        with pytest.raises(CMMError, match="4 ball lines, 3 usable"):
            cmm.measure()
        with pytest.raises(CMMTimeout, match=r"not finished within 0\.2 s"):
            cmm.measure()
        os.write(master, proto.format_line(["ERR", "3", "BUSY", "try later"]))
        with pytest.raises(CMMError, match="BUSY"):
            cmm.measure()


def test_spy_url_dumps_the_wire(pty: tuple[int, str], tmp_path: Path) -> None:
    master, port = pty
    dump = tmp_path / "wire.txt"
    with CMM(f"spy://{port}?file={dump}", timeout_s=1.0) as cmm:
        os.write(master, answer(1, BALLS))
        assert len(cmm.measure().balls) == 3
    text = dump.read_text()
    assert "MEAS" in text and "BALL" in text


def test_a_missing_port_says_what_to_check() -> None:
    with pytest.raises(CMMError, match="cannot open CMM port"):
        CMM("/nonexistent/cmm-port")
