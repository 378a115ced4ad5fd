"""Multi-start coordinate exchange: the best start by the index, start 0 is the single exchange, and the same
poses on every backend."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.poses import coordinate_exchange, multistart_exchange
from hil.cli import main
from kinematics import Geometry, default_geometry_path, load_geometry


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_the_best_start_is_kept_and_start_0_is_the_single_exchange(geometry: Geometry) -> None:
    result = multistart_exchange(geometry, 10, seed=7, starts=3, max_passes=2)
    assert len(result.values) == 3 and len(set(result.values)) == 3
    assert result.values[result.best_start] == max(result.values) == result.best.history[-1]
    single = coordinate_exchange(geometry, 10, np.random.default_rng(7), max_passes=2)
    assert single.history[-1] == result.values[0]
    with pytest.raises(CalibrationError, match="--starts must be at least 1"):
        multistart_exchange(geometry, 10, seed=7, starts=0)


@pytest.mark.slow
def test_dask_local_and_jobs_1_choose_the_same_poses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    common = ["poses", "--method", "coordinate-exchange", "-n", "10", "--starts", "4", "--seed", "3", "--no-progress"]
    assert main([*common, "--jobs", "1", "-o", str(tmp_path / "serial.csv"), "--ball-noise", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "4 starts on jobs 1: nai" in out and "x the median of 9 random sets of 10 poses" in out
    assert "Cramér–Rao floor after calibration at ball noise 0.01 mm: position" in out
    assert main([*common, "--dask", "local", "--jobs", "2", "-o", str(tmp_path / "dask.csv")]) == 0
    assert "4 starts on dask local (2 workers)" in capsys.readouterr().out
    assert (tmp_path / "serial.csv").read_bytes() == (tmp_path / "dask.csv").read_bytes()
