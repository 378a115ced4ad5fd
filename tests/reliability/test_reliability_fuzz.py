"""Reliability, fuzzing (fast profile): the CAN frame decoders, the CMM line parser and driver, and the geometry and
CSV loaders take arbitrary bytes and raise only their own typed errors.

The targets and seeds are shared with benchmarks/bench_reliability.py (group `fuzz`), which runs each with
10^4 inputs through hypothesis and, where it installs, through atheris (coverage-guided).
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import can
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibration.errors import CalibrationError
from calibration.samples import read_poses_csv, read_samples_csv
from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.cmm import CMM
from drivers.cmm import serial_protocol as proto
from drivers.errors import CMMError
from kinematics import GeometryError, load_geometry
from tests.helpers import DEFAULT_GEOMETRY

Target = Callable[[bytes], None]

SEEDS: dict[str, list[bytes]] = {
    "can_frames": [bytes([0]) + bytes(5), bytes([1]) + bytes(6), bytes([2, 5]), bytes([3]) + bytes(8)],
    "cmm_lines": [proto.format_ball(proto.BallRecord(1, "P1", (1.0, 2.0, 3.0), "OK")),
                  proto.format_line(["END", "1", "4", "OK"]), proto.format_line(["ERR", "1", "BUSY", "x"])],
    "cmm_driver": [proto.format_line(["ACK", "1"]) + proto.format_ball(proto.BallRecord(1, "P1", (1.0, 2.0, 3.0),
                                                                                        "OK"))],
    "geometry_toml": [DEFAULT_GEOMETRY.read_bytes()],
    "csv_files": [b"s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n1,2,3,4,5,6,0,0,1800,0,0,0\n",
                  b"x,y,z,roll,pitch,yaw,pose_id\n0,0,1800,0,0,0,1\n"],
}


def fuzz_targets(stack: contextlib.ExitStack) -> dict[str, Target]:
    """Target name -> function of raw bytes that may raise only the target's typed errors (resources on `stack`)."""
    bus = stack.enter_context(can.Bus(interface="virtual", channel="fuzz-can"))
    legs = LegNetwork(bus, use_canopen_nodes=False)  # never started: frames go straight into notify
    ids = [cp.encoder_tpdo_id(0), cp.drive_status_id(2), cp.HEARTBEAT_BASE + 3, cp.EMCY_BASE + 0x14, cp.SYNC_ID]
    folder = Path(tempfile.mkdtemp(prefix="stewart-fuzz-"))
    stack.callback(shutil.rmtree, folder, True)
    loop = stack.enter_context(serial.serial_for_url("loop://", timeout=0.01))
    cmm = CMM(loop, timeout_s=0.2, retries=0)

    def can_frames(data: bytes) -> None:
        if not data:
            return
        can_id = ids[data[0] % len(ids)] if data[0] < 200 else int.from_bytes(data[:2], "little") & 0x7FF
        payload = data[1:9]
        legs.notify(can_id, payload, 0.0)  # never raises: bad frames are counted
        for decode in (cp.decode_encoder_tpdo, cp.decode_emcy):
            with contextlib.suppress(cp.FrameError):
                decode(payload)
        for codec in legs.drives.codecs:  # the CiA 408 status TPDO of the rig's drives
            with contextlib.suppress(ValueError):
                codec.decode(payload)
        legs.latest_readings()
        assert legs.health().frames_received > 0

    def cmm_lines(data: bytes) -> None:
        for line in data.split(b"\n"):
            try:
                fields = proto.parse_line(line)
            except proto.LineError as error:
                assert error.reason in proto.REJECT_REASONS
                continue
            with contextlib.suppress(proto.LineError):
                proto.parse_ball(fields)
            with contextlib.suppress(proto.LineError):
                proto.parse_seq(fields, fields[0], len(fields))

    def cmm_driver(data: bytes) -> None:
        seq = (cmm._seq + 1) % 65536
        end = proto.format_line(["END", str(seq), "0", "OK"])
        loop.reset_input_buffer()
        cmm._buf.clear()
        cmm._discarding = False
        loop.write(data + b"\n" + end)  # the loop port: the device's answer, then our own MEAS echoed back
        with contextlib.suppress(CMMError):
            cmm.measure()

    def geometry(data: bytes) -> None:
        path = folder / "fuzz.toml"
        path.write_bytes(data)
        with contextlib.suppress(GeometryError):
            load_geometry(path)

    def csv_files(data: bytes) -> None:
        path = folder / "fuzz.csv"
        path.write_bytes(data)
        for read in (read_samples_csv, read_poses_csv):
            with contextlib.suppress(CalibrationError):
                read(path)

    return {"can_frames": can_frames, "cmm_lines": cmm_lines, "cmm_driver": cmm_driver, "geometry_toml": geometry,
            "csv_files": csv_files}


def fuzz_inputs(name: str) -> st.SearchStrategy[bytes]:
    """Raw bytes, and seeds of the target with bytes spliced in, cut or repeated."""
    seeds = SEEDS[name]
    spliced = st.tuples(st.sampled_from(seeds), st.integers(0, 8192), st.binary(max_size=64),
                        st.integers(0, 64)).map(lambda t: t[0][:t[1]] + t[2] + t[0][t[1] + t[3]:])
    return st.one_of(st.binary(max_size=512), spliced, st.sampled_from(seeds).map(lambda s: s * 3))


@pytest.fixture(scope="module")
def targets() -> object:
    """The fuzz targets, with their bus, loop port and folder closed at the end."""
    with contextlib.ExitStack() as stack:
        yield fuzz_targets(stack)


@pytest.mark.parametrize("name", list(SEEDS))
def test_arbitrary_bytes_raise_only_typed_errors(targets: dict[str, Target], name: str) -> None:
    examples = 60 if name == "cmm_driver" else 250

    @settings(max_examples=examples, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(data=fuzz_inputs(name))
    def run(data: bytes) -> None:
        targets[name](data)

    run()
