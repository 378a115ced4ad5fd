"""The MCAP writer: round trip through BytesIO and a file, idempotent finish, time flushes, back-pressure; the
writer process: round trip, bad payloads, a file it cannot open, and the log after a SIGKILL of its parent."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.log import format as fmt
from hil.log.process import ProcessLogWriter
from hil.log.writer import LogWriter
from hil.loop.recorder import Recorder
from tests.helpers import REPO_ROOT, wait_for


def test_round_trip_through_bytesio_with_schemas_and_metadata() -> None:
    buffer = io.BytesIO()
    with LogWriter(buffer, metadata={fmt.META_SOFTWARE: {"name": "stewart-hil"}}) as writer:
        for i in range(1000):
            writer.log(fmt.TOPIC_READINGS, {"t_ns": i, "readings_mm": [float(i)] * 6, "age_ns": [0] * 6})
        writer.event("hello")
        writer.metadata(fmt.META_CONFIG, {"rate_hz": 500})
    writer.finish()  # idempotent
    buffer.seek(0)
    reader = make_reader(buffer)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 1001
    messages = list(reader.iter_messages(topics=[fmt.TOPIC_READINGS]))
    assert [json.loads(m[2].data)["t_ns"] for m in messages] == list(range(1000))
    schema, channel, _ = messages[0]
    assert schema is not None and schema.name == "stewart.LegReadings" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata[fmt.META_SOFTWARE] == {"name": "stewart-hil"} and metadata[fmt.META_CONFIG] == {"rate_hz": "500"}


def test_time_flush_makes_messages_readable_before_finish(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    writer = LogWriter(path, flush_interval_s=0.05)
    try:
        writer.log(fmt.TOPIC_READINGS, {"t_ns": 1, "readings_mm": [0.0] * 6, "age_ns": [0] * 6})
        deadline = time.monotonic() + 5.0
        seen = 0
        while time.monotonic() < deadline and not seen:
            time.sleep(0.05)
            contents = fmt.read_log(path)
            seen = len(contents.topic(fmt.TOPIC_READINGS))
        assert seen == 1 and not contents.complete  # recovered from an unfinished file
    finally:
        writer.finish()
    assert fmt.read_log(path).complete


class StalledStream(io.BytesIO):
    """A stream whose writes block until released: a stalled disk."""

    def __init__(self) -> None:
        super().__init__()
        self.release = False
        self.blocked = threading.Event()  # a write is waiting for the release

    def write(self, data: Any) -> int:
        while not self.release:
            self.blocked.set()
            time.sleep(0.001)
        return super().write(data)


def test_stalled_writer_never_blocks_and_drops_are_counted_and_logged() -> None:
    stream = StalledStream()
    stream.release = True
    writer = LogWriter(stream, queue_size=100, flush_interval_s=0.01, chunk_size=64)
    stream.release = False
    writer.log(fmt.TOPIC_SETPOINTS, {"t_ns": -1, "setpoints_mm": [0.0] * 6})
    assert stream.blocked.wait(5.0)  # the writer is now stuck in a write that only this thread can release
    accepted = sum(writer.log(fmt.TOPIC_SETPOINTS, {"t_ns": i, "setpoints_mm": [0.0] * 6}) for i in range(5000))
    # all 5000 calls returned while the writer is stuck: a log() that waited for it would never return
    assert writer.dropped == 5000 - accepted and writer.dropped > 4000
    stream.release = True
    writer.finish()
    stream.seek(0)
    events = [json.loads(m[2].data)["message"] for m in make_reader(stream).iter_messages(topics=[fmt.TOPIC_EVENTS])]
    assert any(f"({writer.dropped} in all)" in e for e in events)


def test_a_payload_that_cannot_be_encoded_costs_that_message_only() -> None:
    buffer = io.BytesIO()
    with LogWriter(buffer) as writer:
        writer.log(fmt.TOPIC_EVENTS, {"message": object()})
        writer.log(fmt.TOPIC_SETPOINTS, {"t_ns": 1, "setpoints_mm": [0.0] * 6}, wait_s=1.0)
    assert writer.error is None and writer.dropped == 1 and writer.written >= 1
    buffer.seek(0)
    assert [json.loads(m[2].data)["t_ns"] for m in make_reader(buffer).iter_messages(topics=[fmt.TOPIC_SETPOINTS])] == [1]


def test_writer_process_round_trip_and_bad_payloads_cost_only_themselves(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with ProcessLogWriter(path, metadata={fmt.META_SOFTWARE: {"name": "stewart-hil"}}) as writer:
        for i in range(5000):
            writer.log(fmt.TOPIC_READINGS, {"t_ns": i, "readings_mm": [float(i)] * 6, "age_ns": [0] * 6})
        writer.log(fmt.TOPIC_EVENTS, {"message": lambda: None})  # cannot be handed over (pickled)
        writer.log(fmt.TOPIC_EVENTS, {"message": {1, 2}})  # handed over, cannot be written as JSON
        writer.event("hello")
        writer.metadata(fmt.META_CONFIG, {"rate_hz": 500})
    writer.finish()  # idempotent
    assert writer.error is None and writer.dropped == 2
    contents = fmt.read_log(path)
    assert contents.complete
    assert [m.payload["t_ns"] for m in contents.topic(fmt.TOPIC_READINGS)] == list(range(5000))
    assert "hello" in [m.payload["message"] for m in contents.topic(fmt.TOPIC_EVENTS)]
    with path.open("rb") as stream:
        metadata = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    assert metadata[fmt.META_SOFTWARE] == {"name": "stewart-hil"} and metadata[fmt.META_CONFIG] == {"rate_hz": "500"}


def test_the_loop_paces_the_hand_over_at_its_cycle_ends_once_per_drain_interval(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with ProcessLogWriter(path, drain_interval_s=2.0) as writer:
        for i in range(3):
            writer.log(fmt.TOPIC_TIMING, {"t_ns": i})
        time.sleep(0.3)
        assert writer.pending == 3  # the sender sleeps its drain interval
        writer.cycle_ended()  # an interval since the last hand-over: now
        assert wait_for(lambda: writer.pending == 0, 1.0)
        writer.log(fmt.TOPIC_TIMING, {"t_ns": 3})
        writer.cycle_ended()  # within the interval: the next cycle end's turn
        time.sleep(0.3)
        assert writer.pending == 1
    assert [m.payload["t_ns"] for m in fmt.read_log(path).topic(fmt.TOPIC_TIMING)] == [0, 1, 2, 3]


def test_the_recorder_ends_each_cycle_on_the_writer_and_a_paced_drain_falls_back_to_its_own_timer(
        tmp_path: Path) -> None:
    with ProcessLogWriter(tmp_path / "recorder.mcap", drain_interval_s=2.0) as writer:
        time.sleep(0.1)
        Recorder(writer).cycle(1, 1, 0, 0, 0)  # its timing message, then the cycle's end: handed over now
        assert wait_for(lambda: writer.pending == 0, 1.0)
    path = tmp_path / "run.mcap"
    with ProcessLogWriter(path, drain_interval_s=0.2) as writer:
        writer.log(fmt.TOPIC_TIMING, {"t_ns": 1})
        writer.cycle_ended()  # handed over, and paced from now on
        assert wait_for(lambda: writer.pending == 0, 1.0)
        writer.log(fmt.TOPIC_TIMING, {"t_ns": 2})  # then no cycle ends any more: the loop stopped
        time.sleep(0.3)
        assert writer.pending == 1  # not on the sender's own 0.2 s timer while paced
        assert wait_for(lambda: writer.pending == 0, 3.0)  # but on its fallback (1 s)
    assert [m.payload["t_ns"] for m in fmt.read_log(path).topic(fmt.TOPIC_TIMING)] == [1, 2]


def test_writer_process_that_cannot_open_the_file_is_an_error_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-folder" / "run.mcap"
    with pytest.raises(OSError, match=r"no-such-folder/run\.mcap"):
        ProcessLogWriter(missing)


CONTROL_PROCESS = """
import sys, time
from hil.log import format as fmt
from hil.log.process import ProcessLogWriter
writer = ProcessLogWriter(sys.argv[1], flush_interval_s=0.5)
for i in range(2000):
    writer.log(fmt.TOPIC_READINGS, {"t_ns": i, "readings_mm": [float(i)] * 6, "age_ns": [0] * 6})
while writer.pending:
    time.sleep(0.01)
time.sleep(0.05)  # the last batch is in the pipe
print(writer.writer_pid, flush=True)
time.sleep(60)
"""


def test_the_log_survives_a_sigkill_of_the_control_process_with_its_footer(tmp_path: Path) -> None:
    """The writer process reads the end of its pipe when its parent dies and finishes the file; SIGINT (the
    operator's Ctrl-C) and SIGTERM (`timeout`'s, to the whole group) are not its to act on while its parent
    lives: the controller stops, logs why, and ends the log."""
    path = tmp_path / "killed.mcap"
    parent = subprocess.Popen([sys.executable, "-c", CONTROL_PROCESS, str(path)], stdout=subprocess.PIPE, text=True,
                              cwd=REPO_ROOT)
    try:
        assert parent.stdout is not None
        writer_pid = int(parent.stdout.readline())
        for sent in (signal.SIGINT, signal.SIGTERM):
            os.kill(writer_pid, sent)
            time.sleep(0.2)
            assert Path(f"/proc/{writer_pid}").exists(), f"the writer process ended on {sent.name}"
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and Path(f"/proc/{writer_pid}").exists():
            time.sleep(0.05)
        assert not Path(f"/proc/{writer_pid}").exists(), "the writer process outlived the end of its pipe"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    contents = fmt.read_log(path)
    assert contents.complete  # footer and summary: the writer finished the file
    assert [m.payload["t_ns"] for m in contents.topic(fmt.TOPIC_READINGS)] == list(range(2000))
