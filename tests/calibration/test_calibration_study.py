"""The §5.1 study on a few rows: beats the paper, sits near the Cramér–Rao floor, same result for any --jobs."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.study.paper import PAPER_INITIAL, paper_row
from calibration.study.runner import rig_scale, run_study, study_geometry
from kinematics import Geometry, default_geometry_path, load_geometry
from tests.helpers import REPO_ROOT


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


def test_paper_figures_are_transcribed() -> None:
    assert paper_row("III", 1, 0.1) == (0.4108, 59.0, 0.9880, 39.0, 0.0511, 59.0)
    assert paper_row("I", 3, 0.1)[3] == -2.0
    assert paper_row("II", 4, 0.0001) == (0.0157, 95.0, 0.1525, 87.0, 0.0045, 94.0)
    assert PAPER_INITIAL["III"] == (1.0019, 1.6196, 0.1246)


def test_small_study_beats_the_paper_and_tracks_the_floor(geometry: Geometry) -> None:
    result = run_study(geometry, trials=2, seed=1, parameter_sets=("I", "III"), noise_variances=(0.0001, 0.1),
                       pose_sets=(1, 3), validation_poses=30)
    assert len(result.rows) == 8 and not result.failing_rows()
    for row in result.rows:
        assert row.failures == 0
        assert 0.6 < row.position_rms / row.floor_position < 1.6, row
    text = result.markdown()
    assert "Table 1: parameter set I" in text and "Table 3: parameter set III" in text
    assert "| 1 | 0.1 |" in text and "39%" in text and "CR floor pos." in text
    assert "rows with reductions ≥ the paper's: 8 of 8" in result.summary()
    assert result.to_dict()["rows"][0]["beats_paper"] is True


def test_jobs_do_not_change_the_numbers(geometry: Geometry) -> None:
    kwargs = dict(trials=2, seed=3, parameter_sets=("II",), noise_variances=(0.01,), pose_sets=(1,),
                  models=("48", "42"), validation_poses=20)
    serial = run_study(geometry, jobs=1, **kwargs)  # type: ignore[arg-type]
    parallel = run_study(geometry, jobs=2, **kwargs)  # type: ignore[arg-type]
    assert [r.position_rms for r in serial.rows] == [r.position_rms for r in parallel.rows]
    # the 42-parameter model cannot follow the true scale errors: it stays far above the 48 model
    assert serial.rows[0].extra_position_rms["42"] > 1.5 * serial.rows[0].position_rms


def test_study_prior_matches_the_parameter_set(geometry: Geometry) -> None:
    g = study_geometry(geometry, 0.1)
    assert g.tolerance.joint == pytest.approx(np.sqrt(0.1)) and g.tolerance.scale == pytest.approx(np.sqrt(0.1) / 1180)
    with pytest.raises(CalibrationError, match="unknown study rows"):
        run_study(geometry, trials=1, parameter_sets=("IV",))


def test_a_precision_rig_gets_levels_scaled_to_its_stroke(geometry: Geometry) -> None:
    precision = load_geometry(REPO_ROOT / "configs" / "precision-100.toml")
    assert rig_scale(geometry) == 1.0 and rig_scale(precision) == pytest.approx(36.0 / 1180.0)
    result = run_study(precision, trials=2, seed=2, parameter_sets=("III",), noise_variances=(0.001,), pose_sets=(1,),
                       validation_poses=20)
    row = result.rows[0]
    assert row.failures == 0 and row.beats_paper()
    assert 0.6 < row.position_rms / row.floor_position < 1.6 and row.floor_position < 0.001
    assert "levels scaled to the rig by 0.0305" in result.summary() and "levels × 0.03051" in result.markdown()
    assert "| 0.000" in result.markdown()  # micrometre figures keep their digits
