"""The log format: Foxglove schemas, sample messages to a SampleSet, and recovery from damaged logs."""

from __future__ import annotations

from pathlib import Path

import jsonschema
import numpy as np
import pytest

from hil.log import format as fmt
from hil.log.writer import LogWriter
from kinematics.pose import quaternion_from_euler


def test_pose_messages_validate_against_the_foxglove_schemas() -> None:
    pose = np.array([100.0, -50.0, 1800.0, 0.1, -0.05, 0.2])
    jsonschema.validate(fmt.pose_in_frame(pose, 1_700_000_000_123_456_789), fmt.SCHEMAS["foxglove.PoseInFrame"])
    jsonschema.validate(fmt.frame_transform(pose, 5), fmt.SCHEMAS["foxglove.FrameTransform"])
    jsonschema.validate(fmt.log_event("x", 5, fmt.LOG_ERROR), fmt.SCHEMAS["foxglove.Log"])
    message = fmt.pose_in_frame(pose, 1_700_000_000_123_456_789)
    assert message["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert message["pose"]["position"]["z"] == pytest.approx(1.8)  # Foxglove works in metres
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"frame_id": "base"}, fmt.SCHEMAS["foxglove.PoseInFrame"])
    # the loop's one conversion for both gives the same two messages, the quaternion of kinematics.pose
    assert fmt.pose_and_transform(pose, 5) == (fmt.pose_in_frame(pose, 5), fmt.frame_transform(pose, 5))
    rotation = fmt.frame_transform(pose, 5)["rotation"]
    np.testing.assert_allclose([rotation[k] for k in "xyzw"], quaternion_from_euler(pose[3:]), rtol=0, atol=1e-15)


def write_samples(path: Path, count: int, flush_interval_s: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(0)
    poses = rng.uniform([-200, -200, 1650, -0.17, -0.17, -0.17], [200, 200, 1950, 0.17, 0.17, 0.17], (count, 6))
    with LogWriter(path, flush_interval_s=flush_interval_s, chunk_size=2048) as writer:
        for i, pose in enumerate(poses):
            writer.log(fmt.TOPIC_SAMPLES, fmt.sample_message(i, np.full(6, 500.0 + i), pose, np.eye(6) * 1e-4, 0.003,
                                                             pose, np.zeros((4, 3)), i))
    return poses


def test_samples_round_trip_into_a_sample_set(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    poses = write_samples(path, 30)
    samples = fmt.read_samples(path)
    assert len(samples) == 30 and samples.extra["pose_id"][:3] == ("0", "1", "2")
    np.testing.assert_allclose(samples.poses, poses, atol=1e-12)
    np.testing.assert_allclose(samples.readings[:, 0], 500.0 + np.arange(30))
    assert samples.covariances is not None and samples.balls is not None and samples.balls.shape == (30, 4, 3)


def test_truncated_log_recovers_every_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_samples(path, 200)
    data = path.read_bytes()
    previous = 0
    for cut in range(len(data) // 20, len(data), len(data) // 20):
        damaged = tmp_path / f"cut{cut}.mcap"
        damaged.write_bytes(data[:cut])
        contents = fmt.read_log(damaged)
        count = len(contents.topic(fmt.TOPIC_SAMPLES))
        assert not contents.complete and contents.damage
        assert count >= previous  # more file, never fewer samples
        previous = count
    assert previous > 150


def test_garbage_file_and_missing_file_are_typed_errors(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(fmt.LogFormatError, match="not an MCAP log"):
        fmt.read_log(garbage)
    with pytest.raises(fmt.LogFormatError, match="cannot open"):
        fmt.read_log(tmp_path / "missing.mcap")
