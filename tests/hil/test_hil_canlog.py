"""CAN frames of an MCAP log in the files CAN tools open: written by python-can's writers, read back by its readers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader

from hil.cli import main
from hil.log import format as fmt
from hil.log.can_export import CanExportError, frames_from_log, read_can_log, write_can_log
from hil.log.process import ProcessLogWriter
from hil.log.writer import LogWriter
from hil.loop.recorder import Recorder

READABLE = (".blf", ".asc", ".log", ".csv", ".trc")


def write_frames_log(path: Path) -> list[tuple[int, bytes, bool]]:
    """A real MCAP log (LogWriter) with 40 cycles of SYNC, six encoder TPDOs and six set-points; the frames."""
    expected: list[tuple[int, bytes, bool]] = []
    t0 = 10_000_000_000
    with LogWriter(path) as log:
        for cycle in range(40):
            deadline = t0 + cycle * 2_000_000
            rx: list[dict[str, Any]] = [{"t_ns": deadline + 300_000 + 10_000 * leg, "id": 0x181 + leg,
                   "data": (cycle * 6 + leg).to_bytes(4, "little").hex() + "0f"} for leg in range(6)]
            tx: list[dict[str, Any]] = [{"t_ns": deadline, "id": 0x080, "data": ""}] + [
                {"t_ns": deadline + 900_000 + leg, "id": 0x211 + leg, "data": (cycle + leg).to_bytes(4, "little").hex()}
                for leg in range(6)]
            log.log(fmt.TOPIC_CAN_RX, {"t_ns": deadline, "frames": rx})
            log.log(fmt.TOPIC_CAN_TX, {"t_ns": deadline, "frames": tx})
            frames = [(f["t_ns"], f["id"], bytes.fromhex(f["data"]), True) for f in rx]
            frames += [(f["t_ns"], f["id"], bytes.fromhex(f["data"]), False) for f in tx]
            expected += [(i, d, r) for _, i, d, r in sorted(frames, key=lambda f: f[0])]
    return expected


@pytest.mark.parametrize("suffix", READABLE)
def test_frames_round_trip_through_python_can_files(tmp_path: Path, suffix: str) -> None:
    expected = write_frames_log(tmp_path / "run.mcap")
    messages = frames_from_log(fmt.read_log(tmp_path / "run.mcap"))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in messages] == expected
    out = tmp_path / f"frames{suffix}"
    assert write_can_log(out, messages) == len(expected) == 40 * 13
    back = read_can_log(out)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(i, d) for i, d, _ in expected]
    assert [m.timestamp for m in back] == sorted(m.timestamp for m in back)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["run.mcap", out.name])  # no temp file left


def test_unknown_suffix_and_missing_writer_say_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(CanExportError, match=r"cannot write CAN frames as '\.pcap'.*Fix: .*\.blf"):
        write_can_log(tmp_path / "frames.pcap", [])
    try:
        import asammdf  # noqa: F401
    except ImportError:
        with pytest.raises(CanExportError, match=r"\.mf4.*Fix: pip install \"python-can\[mf4\]\""):
            write_can_log(tmp_path / "frames.mf4", [can.Message(arbitration_id=1, data=b"")])
        assert list(tmp_path.iterdir()) == []
    else:
        assert write_can_log(tmp_path / "frames.mf4", [can.Message(arbitration_id=1, data=b"\x01")]) == 1


def test_stewart_export_can_writes_the_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    expected = write_frames_log(tmp_path / "run.mcap")
    assert main(["export", str(tmp_path / "run.mcap"), "--can", str(tmp_path / "frames.blf")]) == 0
    assert f"{len(expected)} CAN frames" in capsys.readouterr().out
    assert len(read_can_log(tmp_path / "frames.blf")) == len(expected)
    assert main(["export", str(tmp_path / "run.mcap"), "--can", str(tmp_path / "frames.blf")]) == 1
    assert "already exists" in capsys.readouterr().err


def test_frames_the_recorder_hands_over_as_tuples_are_the_same_bytes_in_the_log(tmp_path: Path) -> None:
    """fmt.CanFrames (what the loop's recorder logs) through the writer process (pickled across) and the thread
    writer: each message's bytes in the MCAP are those of the frames written as dicts by hand."""
    frames = [(10_000_000_000, 0x080, b""), (10_000_300_000, 0x181, bytes.fromhex("e80300000f")),
              (10_000_900_000, 0x211, bytes.fromhex("1f00d0070000"))]
    by_hand = (b'{"t_ns":10000000000,"frames":[{"t_ns":10000000000,"id":128,"data":""},{"t_ns":10000300000,'
               b'"id":385,"data":"e80300000f"},{"t_ns":10000900000,"id":529,"data":"1f00d0070000"}]}')
    for name, writer in (("process", ProcessLogWriter), ("thread", LogWriter)):
        path = tmp_path / f"{name}.mcap"
        with writer(path) as log:
            log.log(fmt.TOPIC_CAN_TX, {"t_ns": 10_000_000_000, "frames": fmt.CanFrames(frames)}, 1)
        with path.open("rb") as stream:
            (data,) = [message.data for _, channel, message in make_reader(stream).iter_messages()
                       if channel.topic == fmt.TOPIC_CAN_TX]
        assert data == by_hand, name
    assert [(f.arbitration_id, bytes(f.data)) for f in frames_from_log(fmt.read_log(path))] == [
        (i, d) for _, i, d in frames]


def test_frames_tapped_after_the_loops_last_cycle_are_logged_when_the_controller_closes(tmp_path: Path) -> None:
    """The drives' last status TPDO can come between the loop's last cycle and its end (a campaign's end waits
    for it): the recorder hands those frames over too (CI saw a log end on ACTIVE where the drives were in HOLD)."""
    path = tmp_path / "end.mcap"
    with LogWriter(path) as log:
        recorder = Recorder(log)
        recorder.frame("tx", 0x080, b"", 1_000)
        recorder.cycle(2_000, 0, 0, 0, 0)
        recorder.frame("rx", 0x191, bytes.fromhex("0f00"), 3_000)  # after the last cycle: ACTIVE
        recorder.frame("rx", 0x191, bytes.fromhex("0b00"), 4_000)  # HOLD
        recorder.frames_after_the_last_cycle()
    rx = [(f["id"], f["data"]) for m in fmt.read_log(path).topic(fmt.TOPIC_CAN_RX) for f in m.payload["frames"]]
    assert rx == [(0x191, "0f00"), (0x191, "0b00")]
