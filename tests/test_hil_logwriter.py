"""The MCAP writer: round trip through BytesIO and a file, idempotent finish, time flushes, back-pressure."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from hil import logformat as fmt
from hil.logwriter import LogWriter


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
