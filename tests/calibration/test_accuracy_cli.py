"""`stewart calibrate -o` writes the covariance and `stewart accuracy` maps it: real files, real errors."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib.image as plt_image
import numpy as np
import pytest

from calibration import perturbed_geometry, random_poses, simulate_samples, write_poses_csv, write_samples_csv
from calibration.accuracy import MAP_COLUMNS
from hil.cli import main
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("accuracy")
    nominal = load_geometry(DEFAULT_GEOMETRY)
    rng = np.random.default_rng(21)
    truth = perturbed_geometry(nominal, 1.0, rng)
    write_samples_csv(folder / "samples.csv", simulate_samples(truth, random_poses(nominal, 40, rng), 0.01, rng))
    assert main(["calibrate", str(folder / "samples.csv"), "--geometry", str(DEFAULT_GEOMETRY), "--folds", "0",
                 "-o", str(folder / "cal.toml")]) == 0
    return folder / "cal.toml"


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames or ()) == MAP_COLUMNS
        return list(reader)


def test_calibrate_writes_the_covariance_of_its_free_parameters(calibrated: Path) -> None:
    covariance = load_geometry(calibrated).covariance
    assert covariance is not None and covariance.model == "48" and len(covariance.names) == 48
    assert covariance.names[16] == "leg3.base.x"
    assert np.all(np.linalg.eigvalsh(covariance.matrix) > 0)
    assert 0.0 < covariance.sigma[6] < 1.0  # leg1.offset, mm: tighter than its 1 mm tolerance prior


def test_accuracy_writes_the_map_summary_and_figure(calibrated: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out, figure = tmp_path / "map.csv", tmp_path / "map.png"
    assert main(["accuracy", str(calibrated), "--random", "50", "--seed", "4", "-o", str(out),
                 "--figure", str(figure)]) == 0
    text = capsys.readouterr().out
    rows = _rows(out)
    assert len(rows) == 50 and all(r["status"] == "inside" for r in rows)
    sigma = np.array([float(r["sigma_pos_um"]) for r in rows])
    axes = np.array([[float(r[f"sigma_{a}_um"]) for a in "xyz"] for r in rows])
    np.testing.assert_allclose(np.sqrt(np.sum(axes**2, axis=1)), sigma, rtol=1e-5)
    bound = np.array([float(r["bound95_pos_um"]) for r in rows])
    assert np.all((bound > 1.61 * sigma) & (bound < 1.97 * sigma))
    worst = rows[int(np.argmax(sigma))]
    assert f"worst {sigma.max():.4g} µm" in text and f"x {float(worst['x_mm']):.4g}," in text
    assert f"median {np.median(sigma):.4g} µm" in text
    image = plt_image.imread(figure)
    assert image.shape[0] > 300 and image.std() > 0.05
    # the same again is refused, and nothing is replaced
    before = out.read_bytes()
    assert main(["accuracy", str(calibrated), "--grid", "2", "-o", str(out)]) == 1
    assert out.read_bytes() == before


def test_grid_and_given_poses_with_outside_ones(calibrated: Path, tmp_path: Path) -> None:
    assert main(["accuracy", str(calibrated), "--grid", "2", "-o", str(tmp_path / "grid.csv")]) == 0
    grid = _rows(tmp_path / "grid.csv")
    assert len(grid) == 64 and {r["z_mm"] for r in grid} == {"1650.0", "1950.0"}
    geometry = load_geometry(calibrated)
    poses = np.stack([geometry.home, geometry.home + np.array([0.0, 0.0, 400.0, 0, 0, 0])])
    write_poses_csv(tmp_path / "poses.csv", poses)
    assert main(["accuracy", str(calibrated), "--poses", str(tmp_path / "poses.csv"),
                 "-o", str(tmp_path / "given.csv")]) == 0
    inside, outside = _rows(tmp_path / "given.csv")
    assert inside["status"] == "inside" and float(inside["sigma_pos_um"]) > 0
    assert outside["status"] == "outside workspace" and outside["sigma_pos_um"] == outside["bound95_ori_arcsec"] == ""


def test_a_geometry_without_covariance_is_one_line_with_the_fix(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "map.csv"
    assert main(["accuracy", str(DEFAULT_GEOMETRY), "--random", "5", "-o", str(out)]) == 1
    error = capsys.readouterr().err.strip()
    assert error.startswith(f"error: {DEFAULT_GEOMETRY}: the geometry carries no [covariance] table")
    assert "Fix: run stewart calibrate" in error and "\n" not in error and not out.exists()


@pytest.mark.parametrize(("option", "says"), [(["--grid", "9"], "is 531441 poses"),
                                              (["--random", "0"], "need at least one pose")])
def test_bad_pose_requests_are_one_line(calibrated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        option: list[str], says: str) -> None:
    out = tmp_path / "map.csv"
    assert main(["accuracy", str(calibrated), *option, "-o", str(out)]) == 1
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and says in error and "Fix:" in error and not out.exists()


def test_help_names_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["accuracy", "--help"])
    text = capsys.readouterr().out
    assert done.value.code == 0
    assert all(option in text for option in ("--poses", "--grid", "--random", "--seed", "--figure", "--force"))
