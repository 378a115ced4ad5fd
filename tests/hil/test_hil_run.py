"""Pose plans for `stewart run`: ids, and errors that name the file and what to fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.log import format as fmt
from hil.run import load_plan, plan_from_log, poses_csv_text


def test_plan_ids_default_to_row_numbers_and_round_trip_through_the_log_metadata(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("x,y,z,roll,pitch,yaw\n0,0,1800,0,0,0\n10,-5,1750,1,2,3\n")
    poses, ids = load_plan(path)
    assert ids == [0, 1] and poses[1, 3] == pytest.approx(np.radians(1.0))
    contents = fmt.LogContents(metadata={fmt.META_CAMPAIGN: {"poses_csv": poses_csv_text(poses, [7, 9])}})
    again, again_ids = plan_from_log(contents, "run.mcap")
    assert again_ids == [7, 9]
    np.testing.assert_allclose(again, poses, atol=1e-12)


def test_bad_pose_ids_are_named_with_the_file_and_row(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("x,y,z,roll,pitch,yaw,pose_id\n0,0,1800,0,0,0,a1\n")
    with pytest.raises(ValueError, match=r"p\.csv: data row 1: pose_id 'a1' is not a whole number"):
        load_plan(path)
    path.write_text("x,y,z,roll,pitch,yaw,pose_id\n0,0,1800,0,0,0,3\n0,0,1801,0,0,0,3\n")
    with pytest.raises(ValueError, match="pose_id values repeat"):
        load_plan(path)


def test_a_log_without_a_plan_says_to_give_poses() -> None:
    with pytest.raises(ValueError, match="--poses"):
        plan_from_log(fmt.LogContents(), "old.mcap")
