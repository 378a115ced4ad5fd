"""The outside rig's own devices against the standards, before the campaign trusts them: its I++ server answers
the specification's literal lines, and the python canopen library as a master steps its CiA 408 drive through the
profile's states, moves it, and sees it fault-hold when the master's heartbeat stops."""

from __future__ import annotations

import socket
import struct
import time

import can
import canopen
import numpy as np

from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, wait_for
from tests.outside_rig.drive import ACTIVE, DISABLED, FAULT_HOLD, HEARTBEAT_LOST, HOLD, INIT, AxisDrive
from tests.outside_rig.ipp_server import IppServer
from tests.outside_rig.plant import Plant
from tests.outside_rig.truth import CMM_FRAME, hidden_truth

BALL = np.array([[1000.0, 1000.0, 500.0]])


def ticked(drive: AxisDrive) -> bool:
    """One tick of the rig's clock (the heartbeat watch, the end of a fault reaction); True."""
    drive.tick(time.monotonic())
    return True


def _exchange(sock: socket.socket, line: str, answers: int) -> list[str]:
    sock.sendall(line.encode("ascii") + b"\r\n")
    got = b""
    while got.count(b"\r\n") < answers:
        got += sock.recv(4096)
    return got.decode("ascii").split("\r\n")[:-1]


def test_the_ipp_server_answers_the_specifications_lines_and_probes_the_ball() -> None:
    server = IppServer(lambda: BALL, noise_mm=0.0).start()
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
            assert _exchange(sock, "00001 StartSession()", 2) == ["00001 &", "00001 %"]
            assert _exchange(sock, "00010 IsHomed()", 3) == ["00010 &", "00010 # IsHomed(1)", "00010 %"]
            assert _exchange(sock, "E0010 GetErrStatusE()", 3) == ["E0010 &", "E0010 # ErrStatus(0)", "E0010 %"]
            assert _exchange(sock, "00020 EnumTools()", 4) == ["00020 &", '00020 # "RefTool"', '00020 # "Stylus_D4"',
                                                               "00020 %"]
            assert _exchange(sock, '00030 ChangeTool("Stylus_D4")', 2) == ["00030 &", "00030 %"]
            assert _exchange(sock, "00040 OnPtMeasReport(X(), Y(), Z(), IJK(), ER())", 2)[1] == "00040 %"
            assert _exchange(sock, "00050 GoTo(X(1000), Y(1000), Z(540))", 2)[1] == "00050 %"
            lines = _exchange(sock, "00060 PtMeas(X(1000), Y(1000), Z(510), IJK(0, 0, 1))", 3)
            assert lines[0] == "00060 &" and lines[2] == "00060 %"
            assert lines[1] == "00060 # X(1000.00000), Y(1000.00000), Z(512.00000), IJK(0.00000, 0.00000, " \
                               "1.00000), ER(2.00000)"  # the tip centre: ball radius 10 + tip radius 2
            assert _exchange(sock, "00070 GoTo(X(10000000))", 2) == [
                "00070 &", '00070 ! Error(3, 1008, "GoTo", "Target position out of machine volume")']
            assert _exchange(sock, "00080 GoTo(X(1000), Y(1000), Z(400))", 2)[1] == \
                '00080 ! Error(2, 0514, "GoTo", "Use ClearAllErrors to continue")'
            assert _exchange(sock, "00090 ClearAllErrors()", 2)[1] == "00090 %"
            assert _exchange(sock, "00100 GoTo(X(1000), Y(1000), Z(400))", 2)[1] == \
                '00100 ! Error(3, 2504, "GoTo", "Collision")'  # straight through the ball
            assert _exchange(sock, "0011 Home()", 1) == ['E0000 ! Error(2, 0001, "", "Illegal tag")']
            assert _exchange(sock, "09999 EndSession()", 2)[1] == "09999 %"
    finally:
        server.stop()


def test_canopen_as_master_steps_the_outside_drive_and_it_fault_holds_without_the_heartbeat() -> None:
    truth = hidden_truth(load_geometry(DEFAULT_GEOMETRY), 1)
    plant = Plant(truth, CMM_FRAME)
    start = float(plant.readings()[0])
    eds = str(REPO_ROOT / "configs" / "cia408-axis.eds")
    with can.Bus(interface="virtual", channel="outside-drive") as device_bus, \
            can.Bus(interface="virtual", channel="outside-drive") as master_bus:
        rig_net, master = canopen.Network(device_bus), canopen.Network(master_bus)
        drive = AxisDrive(rig_net, 0x11, REPO_ROOT / "configs" / "cia408-axis.eds", plant, 0)
        rig_net.connect()
        master.connect()
        try:
            node = master.add_node(0x11, eds)
            drive.boot()
            status = node.sdo[0x6041]
            assert status.raw & 0xF == INIT
            node.sdo[0x6042].raw = 1
            node.sdo[0x6043].raw = 9
            node.sdo[0x6614][1].raw = round(start * 1000)
            node.sdo[0x1016][1].raw = (0x7F << 16) | 200
            for word, state in ((0x08, INIT), (0x09, DISABLED), (0x0B, HOLD), (0x0F, ACTIVE)):
                node.sdo[0x6040].raw = word
                assert status.raw & 0xF == state
            node.nmt.state = "OPERATIONAL"
            assert wait_for(lambda: drive.operational)
            drive.tick(time.monotonic())  # the PDOs as the node holds them now (the rig's ticker does this)
            beat = master_bus.send_periodic(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False), 0.05)
            target = round((start + 5.0) * 1000)
            master_bus.send(can.Message(arbitration_id=0x211, data=struct.pack("<hHi", 0, 0x0F, target),
                                        is_extended_id=False))
            assert wait_for(lambda: abs(plant.readings()[0] - (start + 5.0)) < 0.01, 5.0)
            assert abs(node.sdo[0x6601][1].raw - target) <= 10
            beat.stop()
            assert wait_for(lambda: ticked(drive) and status.raw & 0xF == FAULT_HOLD, 2.0)
            assert node.sdo[0x604E].raw == HEARTBEAT_LOST
            assert wait_for(lambda: abs(plant.readings()[0] - start) < 0.01, 5.0)  # back on its hold set-point
            node.sdo[0x6040].raw = 0x03
            node.sdo[0x6040].raw = 0x0B  # no heartbeat: the reset is refused
            assert status.raw & 0xF == FAULT_HOLD
        finally:
            master.disconnect()
            rig_net.disconnect()
