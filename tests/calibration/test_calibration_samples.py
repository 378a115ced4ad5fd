"""Samples and their CSV files: round trips through real files, and malformed files that name file, line, column."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration.errors import CalibrationError, SampleFormatError
from calibration.poses import random_poses
from calibration.samples import (
    SAMPLE_COLUMNS,
    SampleSet,
    read_poses_csv,
    read_samples_csv,
    write_poses_csv,
    write_samples_csv,
)
from calibration.simulate import perturbed_geometry, simulate_samples
from kinematics import Geometry, default_geometry_path, load_geometry


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


@pytest.fixture(scope="module")
def samples(geometry: Geometry) -> SampleSet:
    rng = np.random.default_rng(5)
    truth = perturbed_geometry(geometry, 0.3, rng)
    s = simulate_samples(truth, random_poses(geometry, 12, rng), 0.02, rng, keep_balls=True)
    return replace(s, extra={"pose_id": tuple(f"p{i}" for i in range(12)), "note": ("a,b",) * 12})


def test_round_trip_keeps_readings_poses_covariances_balls_and_extra_columns(samples: SampleSet, tmp_path: Path) -> None:
    path = tmp_path / "samples.csv"
    write_samples_csv(path, samples)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:12] == list(SAMPLE_COLUMNS) and "pose_id" in header and "ball4_z" in header
    back = read_samples_csv(path)
    np.testing.assert_allclose(back.readings, samples.readings, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.poses, samples.poses, rtol=1e-14, atol=1e-14)
    assert back.covariances is not None and samples.covariances is not None
    np.testing.assert_allclose(back.covariances, samples.covariances, rtol=1e-12, atol=1e-22)
    assert back.balls is not None and samples.balls is not None
    np.testing.assert_allclose(back.balls, samples.balls, rtol=0, atol=1e-12)
    assert back.extra == samples.extra
    assert back.label(3) == "sample 3 (pose_id=p3)"


def test_minimal_file_in_degrees_reads_as_radians(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    path.write_text("pose_id,s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n"
                    "7,1,2,3,4,5,6,10,20,1800,90,-45,180\n\n")
    s = read_samples_csv(path)
    assert len(s) == 1 and s.covariances is None and s.balls is None and s.extra == {"pose_id": ("7",)}
    np.testing.assert_allclose(s.poses[0], [10, 20, 1800, np.pi / 2, -np.pi / 4, np.pi])


GOOD = "s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n1,2,3,4,5,6,0,0,1800,0,0,0\n"


@pytest.mark.parametrize(("text", "line", "column", "words"), [
    ("s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch\n1,2,3,4,5,6,0,0,1800,0,0\n", 1, "yaw", "missing column"),
    (GOOD + "1,2,3,4,5,6,0,0,1800,0,nan,0\n", 3, "pitch", "not a finite number"),
    (GOOD + "1,2,3,4,five,6,0,0,1800,0,0,0\n", 3, "s5", "'five' is not a number"),
    (GOOD + "1,2,3,4,5,6,0,0,1800,0,0\n", 3, "", "11 fields"),
    (GOOD + "1,2,3,4,5,6,0,0,1800,0,0,\n", 3, "yaw", "'' is not a number"),
    ("", 1, "", "empty"),
    ("s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n", 2, "", "no data rows"),
    ("s1,s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n", 1, "s1", "twice"),
])
def test_malformed_csv_names_file_line_and_column(tmp_path: Path, text: str, line: int, column: str,
                                                  words: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(SampleFormatError) as caught:
        read_samples_csv(path)
    error = caught.value
    assert (error.path, error.line, error.column) == (str(path), line, column)
    assert words in str(error) and str(path) in str(error) and f"line {line}" in str(error) and "Fix:" in str(error)


def test_incomplete_covariance_columns_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "c.csv"
    path.write_text("s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw,cov_x_x\n1,2,3,4,5,6,0,0,1800,0,0,0,1\n")
    with pytest.raises(SampleFormatError, match="covariance columns are incomplete"):
        read_samples_csv(path)


def test_missing_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no such file"):
        read_samples_csv(tmp_path / "none.csv")


def test_sample_set_refuses_nan_and_bad_shapes() -> None:
    with pytest.raises(CalibrationError, match="NaN"):
        SampleSet(np.full((2, 6), np.nan), np.zeros((2, 6)))
    with pytest.raises(CalibrationError, match=r"shape \(N, 6\)"):
        SampleSet(np.zeros((2, 5)), np.zeros((2, 6)))


def test_subset_keeps_every_field(samples: SampleSet) -> None:
    part = samples.subset([4, 1])
    np.testing.assert_array_equal(part.readings, samples.readings[[4, 1]])
    assert part.extra["pose_id"] == ("p4", "p1")
    assert part.balls is not None and part.balls.shape == (2, 4, 3)


def test_poses_csv_round_trip_and_failed_write_leaves_the_old_file(tmp_path: Path, geometry: Geometry) -> None:
    path = tmp_path / "poses.csv"
    poses = random_poses(geometry, 5, np.random.default_rng(1))
    write_poses_csv(path, poses)
    back, extra = read_poses_csv(path)
    np.testing.assert_allclose(back, poses, rtol=1e-14, atol=1e-13)
    assert extra == {}
    before = path.read_text()
    bad = poses.copy()
    bad[2, 1] = np.nan
    with pytest.raises(CalibrationError, match="nothing written"):
        write_poses_csv(path, bad)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]
