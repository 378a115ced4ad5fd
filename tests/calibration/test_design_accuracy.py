"""Poses chosen for the worst place: the g/i criteria of coordinate exchange and the figures they optimise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration import (
    coordinate_exchange,
    cramer_rao,
    design_accuracy,
    pose_covariances,
    random_poses,
    read_poses_csv,
    workspace_sample,
)
from hil.cli import main
from kinematics import Geometry, default_geometry_path, load_geometry


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_the_design_figure_is_the_cramer_rao_floor_of_the_sample(geometry: Geometry) -> None:
    poses = random_poses(geometry, 30, np.random.default_rng(1))
    sample = workspace_sample(geometry)
    assert len(sample) == 200
    _, rms = design_accuracy(geometry, poses, 0.01, "42", sample)
    floor = cramer_rao(geometry, poses, pose_covariances(geometry.balls_platform, poses, 0.01), sample, "42")
    assert rms == pytest.approx(floor.position_mm * 1000.0, rel=1e-6)


@pytest.mark.parametrize(("criterion", "figure"), [("g", 0), ("i", 1)])
def test_exchange_lowers_the_figure_it_is_asked_for(geometry: Geometry, criterion: str, figure: int) -> None:
    start = random_poses(geometry, 10, np.random.default_rng(7))
    result = coordinate_exchange(geometry, 10, np.random.default_rng(8), criterion, "42", max_passes=2, start=start)
    before = design_accuracy(geometry, start, 0.01, "42")
    after = design_accuracy(geometry, result.poses, 0.01, "42")
    assert after[figure] < 0.8 * before[figure]
    assert np.all(np.diff(result.history) >= 0)  # the score is −variance: it only rises


def test_poses_criterion_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.csv"
    assert main(["poses", "--method", "coordinate-exchange", "--criterion", "g", "-n", "8", "--model", "42",
                 "-o", str(out)]) == 0
    text = capsys.readouterr().out
    poses, _ = read_poses_csv(out)
    worst, rms = design_accuracy(load_geometry(default_geometry_path()), poses, 0.01, "42")
    assert f"worst {worst:.4g} µm, rms {rms:.4g} µm" in text
    with pytest.raises(SystemExit):
        main(["poses", "--method", "random", "--criterion", "g", "--index", "nai", "-o", str(tmp_path / "x.csv")])
