"""Reliability, damaged logs: truncated at many offsets or with bytes flipped, a log reads with typed errors only,
never hangs, and gives back every calibration sample whose chunk lies wholly before the damage, unchanged.

The MCAP writer closes a chunk at least every flush interval, so "complete" means "in a chunk that ends before
the damage": the layout (chunk offsets and the samples in each) comes from the intact file's own summary.
The benchmark group `damaged_logs` runs more offsets and flips and quotes the slowest read and peak memory.
"""

from __future__ import annotations

import contextlib
import io
import json
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from calibration.errors import CalibrationError
from hil.log import format as fmt
from hil.log.writer import LogWriter
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
SAMPLES = 40


@dataclass(frozen=True)
class LogLayout:
    """An intact log: its bytes, the samples by pose id, and (chunk end offset, pose ids in it) in file order."""

    data: bytes
    samples: dict[int, dict]
    chunks: tuple[tuple[int, frozenset[int]], ...]

    def complete_before(self, offset: int) -> set[int]:
        """Pose ids of the samples in chunks that end at or before `offset`."""
        out: set[int] = set()
        for end, ids in self.chunks:
            if end <= offset:
                out |= ids
        return out


def write_campaign_like_log(path: Path, samples: int = SAMPLES) -> None:
    """A log like a campaign's: readings every cycle, events, and one sample per pose, in many small chunks."""
    rng = np.random.default_rng(5)
    with LogWriter(path, chunk_size=8 * 1024, metadata={fmt.META_SOFTWARE: {"name": "stewart-hil"}}) as log:
        for pose_id in range(samples):
            for cycle in range(20):
                log.log(fmt.TOPIC_READINGS, {"t_ns": cycle, "readings_mm": rng.uniform(0, 1000, 6).tolist(),
                                             "age_ns": [0] * 6})
            pose = GEOMETRY.home + rng.normal(0, 10, 6) * np.array([1, 1, 1, 0.001, 0.001, 0.001])
            log.log(fmt.TOPIC_SAMPLES, fmt.sample_message(pose_id, rng.uniform(0, 1000, 6), pose, np.eye(6) * 1e-6,
                                                          0.004, pose, rng.normal(0, 500, (3, 3)), pose_id))
            log.event(f"pose {pose_id} done")
            if pose_id % 7 == 0:
                time.sleep(0.002)


def layout_of(path: Path) -> LogLayout:
    """The chunk layout of an intact log, from its summary section."""
    data = path.read_bytes()
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    topics = {c.id: c.topic for c in summary.channels.values()}
    chunks = []
    samples: dict[int, dict] = {}
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        ids = set()
        with contextlib.suppress(EndOfFile):  # the slice holds one chunk record and no footer
            for record in StreamReader(io.BytesIO(data[start:end]), skip_magic=True).records:
                if isinstance(record, Message) and topics[record.channel_id] == fmt.TOPIC_SAMPLES:
                    payload = json.loads(record.data)
                    samples[payload["pose_id"]] = payload
                    ids.add(payload["pose_id"])
        chunks.append((end, frozenset(ids)))
    assert len(samples) == SAMPLES and len(chunks) > 10
    return LogLayout(data, samples, tuple(chunks))


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> LogLayout:
    """One intact campaign-like log and its layout."""
    path = tmp_path_factory.mktemp("logs") / "intact.mcap"
    write_campaign_like_log(path)
    return layout_of(path)


def read_damaged(path: Path, data: bytes) -> tuple[fmt.LogContents | None, float]:
    """read_log of damaged bytes: its contents (None if it raised the typed LogFormatError) and the time taken."""
    path.write_bytes(data)
    start = time.perf_counter()
    try:
        contents: fmt.LogContents | None = fmt.read_log(path)
    except fmt.LogFormatError as error:
        assert "Fix:" in str(error)
        contents = None
    return contents, time.perf_counter() - start


def check_recovery(layout: LogLayout, contents: fmt.LogContents | None, damage_at: int) -> int:
    """Every sample complete before the damage is back, and nothing recovered differs from what was written."""
    recovered = {} if contents is None else {m.payload["pose_id"]: m.payload for m in contents.topic(fmt.TOPIC_SAMPLES)}
    missing = layout.complete_before(damage_at) - set(recovered)
    assert not missing, f"damage at byte {damage_at}: complete samples lost: {sorted(missing)}"
    for pose_id, payload in recovered.items():
        assert payload == layout.samples[pose_id], f"sample {pose_id} came back altered"
    return len(recovered)


def truncation_offsets(layout: LogLayout, count: int) -> list[int]:
    """Evenly spread offsets plus both sides of every chunk boundary."""
    size = len(layout.data)
    offsets = {int(x) for x in np.linspace(0, size - 1, count)}
    for end, _ in layout.chunks:
        offsets |= {end - 1, end, end + 1}
    return sorted(o for o in offsets if 0 <= o < size)


def test_a_log_truncated_anywhere_keeps_every_complete_sample(layout: LogLayout, tmp_path: Path) -> None:
    slowest = 0.0
    for offset in truncation_offsets(layout, 120):
        contents, seconds = read_damaged(tmp_path / "cut.mcap", layout.data[:offset])
        slowest = max(slowest, seconds)
        check_recovery(layout, contents, offset)
        if contents is not None and offset < len(layout.data) - 8:
            assert not contents.complete and contents.damage  # the damage is reported, not raised
    print(f"\n  slowest read of a truncated log: {slowest * 1e3:.1f} ms")


def flip_one_bit(data: bytes, rng: random.Random) -> tuple[bytes, int]:
    """A copy of `data` with one bit flipped at a random offset, and that offset."""
    damaged = bytearray(data)
    offset = rng.randrange(len(damaged))
    damaged[offset] ^= 1 << rng.randrange(8)
    return bytes(damaged), offset


def test_flipped_bytes_give_typed_errors_and_keep_every_sample_before_them(layout: LogLayout, tmp_path: Path) -> None:
    rng = random.Random(11)
    slowest = 0.0
    for _ in range(250):
        damaged, offset = flip_one_bit(layout.data, rng)
        contents, seconds = read_damaged(tmp_path / "flipped.mcap", damaged)
        slowest = max(slowest, seconds)
        check_recovery(layout, contents, offset)
    print(f"\n  slowest read of a log with a flipped bit: {slowest * 1e3:.1f} ms")


def test_samples_of_a_damaged_log_read_with_typed_errors_only(layout: LogLayout, tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    first_end = min(end for end, ids in layout.chunks if ids)
    path.write_bytes(layout.data[:first_end])
    assert len(fmt.read_samples(path)) == len(layout.complete_before(first_end))
    path.write_bytes(layout.data[:100])  # header and metadata, no sample
    with pytest.raises(CalibrationError, match=r"holds no calibration samples.*reading stopped early"):
        fmt.read_samples(path)
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(fmt.LogFormatError, match="not an MCAP log"):
        fmt.read_samples(path)
