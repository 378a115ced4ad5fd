"""The simulated I++ server, fed lines written by hand from the specification's examples over a raw socket:
its answers are the specification's, every violation gets its error and is counted, faults come as asked."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer

BALL = np.array([100.0, 50.0, 40.0])


class Wire:
    """A raw TCP line client: send bytes, read lines with a deadline."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("ipp://").split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=5.0)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def lines(self, count: int) -> list[str]:
        deadline = time.monotonic() + 5.0
        out: list[str] = []
        while len(out) < count:
            while b"\r\n" not in self.buf:
                self.sock.settimeout(max(0.01, deadline - time.monotonic()))
                chunk = self.sock.recv(4096)
                if not chunk:
                    return out
                self.buf += chunk
            line, self.buf = self.buf.split(b"\r\n", 1)
            out.append(line.decode("ascii"))
        return out

    def until_error(self) -> list[str]:
        out: list[str] = []
        while not out or out[-1][6:7] != "!":
            got = self.lines(1)
            if not got:
                return out
            out += got
        return out

    def ask(self, line: str, count: int) -> list[str]:
        self.send(line.encode("ascii") + b"\r\n")
        return self.lines(count)


@pytest.fixture
def server() -> Iterator[IppServer]:
    with IppServer(lambda: {"B1": BALL.copy()}, ProbeConfig(noise_mm=0.0), seed=3) as srv:
        yield srv


@pytest.fixture
def wire(server: IppServer) -> Iterator[Wire]:
    w = Wire(server.url)
    yield w
    w.sock.close()


def start(wire: Wire) -> None:
    assert wire.ask("00010 StartSession()", 2) == ["00010 &", "00010 %"]


def test_the_specs_session(server: IppServer, wire: Wire) -> None:
    start(wire)
    assert wire.ask("00020 ClearAllErrors()", 2) == ["00020 &", "00020 %"]
    assert wire.ask("00030 IsHomed()", 3) == ["00030 &", "00030 # IsHomed(1)", "00030 %"]
    assert wire.ask("00040 Home()", 2) == ["00040 &", "00040 %"]
    assert wire.ask("00050 GetDMEVersion()", 3)[1] == '00050 # DMEVersion("1.4")'
    assert wire.ask("00060 EnumTools()", 4) == ["00060 &", '00060 # "RefTool"', '00060 # "Probe1"', "00060 %"]
    assert wire.ask('00070 ChangeTool("Probe1")', 2) == ["00070 &", "00070 %"]
    assert wire.ask("00080 SetCoordSystem(MachineCsy)", 2) == ["00080 &", "00080 %"]
    assert wire.ask("00090 OnPtMeasReport(X(), Y(), Z(), IJK(), ER())", 2) == ["00090 &", "00090 %"]
    assert wire.ask("00100 SetProp(Tool.PtMeasPar.Search(10))", 2) == ["00100 &", "00100 %"]
    assert wire.ask("00105 GetProp(Tool.PtMeasPar.Search())", 3)[1] == "00105 # Tool.PtMeasPar.Search(10.00000)"
    assert wire.ask("00110 GoTo(X(100), Y(50), Z(80))", 2) == ["00110 &", "00110 %"]
    ack, data, done = wire.ask("00120 PtMeas(X(100), Y(50), Z(50), IJK(0, 0, 1))", 3)
    assert (ack, done) == ("00120 &", "00120 %")
    assert data == "00120 # X(100.000000), Y(50.000000), Z(51.500000), IJK(0.000000, 0.000000, 1.000000), ER(1.500000)"
    assert wire.ask("E0130 GetErrStatusE()", 3) == ["E0130 &", "E0130 # ErrStatus(0)", "E0130 %"]
    assert wire.ask("00140 GoTo(X(10000000))", 2) == [
        "00140 &", '00140 ! Error(3, 1008, "GoTo", "Target position out of machine volume")']
    assert wire.ask("E0150 GetErrStatusE()", 3)[1] == "E0150 # ErrStatus(1)"
    assert wire.ask("00160 IsHomed()", 2)[1] == '00160 ! Error(2, 0514, "IsHomed", "Use ClearAllErrors to continue")'
    assert wire.ask("00170 ClearAllErrors()", 2) == ["00170 &", "00170 %"]
    assert wire.ask("09999 EndSession()", 2) == ["09999 &", "09999 %"]
    assert server.stats.sessions_ended == 1 and server.stats.points == 1
    assert dict(server.violations) == {"0514": 1}


@pytest.mark.parametrize(("line", "answer"), [
    (b"00020 IsHomed()\n", '00020 ! Error(3, 0007, "", "Illegal character")'),  # a bare LF
    (b"00020 Is\rHomed()\r\n", '00020 ! Error(3, 0007, "", "Illegal character")'),
    (b"0020 IsHomed()\r\n", 'E0000 ! Error(2, 0001, "", "Illegal tag")'),
    (b"00020IsHomed()\r\n", '00020 ! Error(2, 0002, "", "No space at pos. 6")'),
    (b"E0000 AbortE()\r\n", 'E0000 ! Error(2, 0001, "AbortE", "Illegal tag")'),
    (b"E0020 IsHomed()\r\n", 'E0020 ! Error(3, 0008, "IsHomed", "Protocol error")'),
    (b"00020 GetErrStatusE()\r\n", '00020 ! Error(3, 0008, "GetErrStatusE", "Protocol error")'),
    (b"00020 IsHomed\r\n", '00020 ! Error(3, 0008, "", "Protocol error")'),
    (b"00020 Fly()\r\n", '00020 ! Error(3, 0501, "Fly", "Unsupported command")'),
    (b"00020 IsHomed(1)\r\n", '00020 ! Error(3, 0502, "IsHomed", "Incorrect arguments")'),
    (b"00020 PtMeas(X(1), Y(2), Z(3), IJK(0, 0, 0))\r\n", '00020 ! Error(2, 1010, "PtMeas", "Vector has no norm")'),
    (b"00020 SetProp(Tool.PtMeasPar.Nonsense(3))\r\n", '00020 ! Error(3, 0510, "SetProp", "Bad property")'),
    (b"00020 StartSession()\r\n", '00020 ! Error(3, 0508, "StartSession", "Bad context")'),
])
def test_each_violation_gets_the_specs_error_and_is_counted(server: IppServer, wire: Wire, line: bytes,
                                                             answer: str) -> None:
    start(wire)
    wire.send(line)
    assert wire.until_error()[-1] == answer
    assert sum(server.violations.values()) == 1


def test_commands_before_startsession_and_tags_reused_in_flight(server: IppServer) -> None:
    slow = IppServer(lambda: {"B1": BALL.copy()}, ProbeConfig(probe_time_s=0.5), seed=1)
    with slow:
        wire = Wire(slow.url)
        assert wire.ask("00005 IsHomed()", 2)[1] == '00005 ! Error(3, 0508, "IsHomed", "Bad context")'
        assert wire.ask("00006 ClearAllErrors()", 2)[1] == "00006 %"  # accepted in any state
        start(wire)
        for line in ("00011 ClearAllErrors()", '00012 ChangeTool("Probe1")', "00013 GoTo(X(100), Y(50), Z(80))"):
            assert wire.ask(line, 2)[1].endswith("%")
        wire.send(b"00020 PtMeas(X(100), Y(50), Z(50), IJK(0, 0, 1))\r\n00020 IsHomed()\r\n")
        lines = wire.lines(3)
        assert lines[:2] == ["00020 &", '00020 ! Error(2, 0001, "IsHomed", "Illegal tag")']
        assert slow.violations["0001"] == 1 and slow.violations["0508"] == 1
        wire.sock.close()


def test_aborte_ends_the_open_transaction(server: IppServer) -> None:
    slow = IppServer(lambda: {"B1": BALL.copy()}, ProbeConfig(probe_time_s=30.0), seed=1)
    with slow:
        wire = Wire(slow.url)
        start(wire)
        wire.ask('00012 ChangeTool("Probe1")', 2)
        assert wire.ask("00020 PtMeas(X(100), Y(50), Z(50), IJK(0, 0, 1))", 1) == ["00020 &"]
        lines = wire.ask("E0001 AbortE()", 3)
        assert set(lines) == {"E0001 &", "E0001 %",
                              '00020 ! Error(2, 0006, "PtMeas", "Transaction aborted (Use ClearAllErrors to Continue)")'}
        assert wire.ask("00030 ClearAllErrors()", 2)[1] == "00030 %"
        wire.sock.close()


def test_the_reported_point_is_the_tip_centre_on_the_true_ball(wire: Wire) -> None:
    start(wire)
    wire.ask('00012 ChangeTool("Probe1")', 2)
    wire.ask("00013 OnPtMeasReport(X(), Y(), Z(), ER())", 2)
    wire.ask("00014 GoTo(X(100), Y(80), Z(80))", 2)
    normal = np.array([0.0, 0.6, 0.8])
    nominal = BALL + 10.0 * normal + np.array([0.0, 0.0, 2.0])  # the ball sits 2 mm lower than nominal
    _, data, _ = wire.ask(f"00020 PtMeas(X({nominal[0]}), Y({nominal[1]}), Z({nominal[2]}), "
                          f"IJK({normal[0]}, {normal[1]}, {normal[2]}))", 3)
    values = [float(v.split("(")[1].rstrip(")")) for v in data[8:].split(", ")]
    assert np.linalg.norm(np.array(values[:3]) - BALL) == pytest.approx(11.5, abs=1e-6)
    assert values[3] == 1.5


def test_injected_faults(server: IppServer, wire: Wire) -> None:
    start(wire)
    wire.ask('00012 ChangeTool("Probe1")', 2)
    wire.ask("00013 GoTo(X(100), Y(50), Z(80))", 2)
    point = "PtMeas(X(100), Y(50), Z(50), IJK(0, 0, 1))"
    server.inject(surface_not_found=1)
    assert wire.ask(f"00020 {point}", 2)[1] == '00020 ! Error(2, 1006, "PtMeas", "Surface not found")'
    wire.ask("00021 ClearAllErrors()", 2)
    assert wire.ask(f"00022 {point}", 3)[2] == "00022 %"
    server.inject(collision=1)
    assert wire.ask(f"00030 {point}", 2)[1] == '00030 ! Error(3, 2504, "PtMeas", "Collision")'
    wire.ask("00031 ClearAllErrors()", 2)
    server.inject(drop=1)
    assert wire.ask(f"00040 {point}", 2) == ["00040 &"]  # and then the line goes dead
    assert server.violations == {}
    assert server.errors == {"1006": 1, "2504": 1}


def test_a_real_collision_and_surface_not_found(server: IppServer, wire: Wire) -> None:
    start(wire)
    wire.ask('00012 ChangeTool("Probe1")', 2)
    assert wire.ask("00013 GoTo(X(100), Y(50), Z(80))", 2)[1] == "00013 %"
    assert wire.ask("00014 GoTo(X(100), Y(50), Z(0))", 2)[1] == '00014 ! Error(3, 2504, "GoTo", "Collision")'
    wire.ask("00015 ClearAllErrors()", 2)
    assert wire.ask("00016 PtMeas(X(300), Y(50), Z(50), IJK(0, 0, 1))", 2)[1] == \
        '00016 ! Error(2, 1006, "PtMeas", "Surface not found")'
