"""`stewart calibrate`, `stewart poses`, `stewart study`: help, real runs in subprocesses, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as plt_image
import numpy as np
import pytest

from calibration.identify import estimation_error
from calibration.poses import random_poses
from calibration.samples import read_poses_csv, write_samples_csv
from calibration.simulate import perturbed_geometry, simulate_samples
from hil.cli import main
from kinematics import Geometry, default_geometry_path, load_geometry, save_geometry
from tests.helpers import stewart, stewart_here


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


@pytest.mark.parametrize(("command", "option"), [("calibrate", "--no-prior"), ("poses", "coordinate-exchange"),
                                                 ("study", "--trials")])
def test_help(command: str, option: str) -> None:
    result = stewart_here(command, "--help")
    assert result.returncode == 0 and option in result.stdout
    assert command in stewart_here("--help").stdout


def test_calibrate_writes_a_geometry_closer_to_the_truth(geometry: Geometry, tmp_path: Path) -> None:
    rng = np.random.default_rng(60)
    truth = perturbed_geometry(geometry, 0.5, rng)
    samples = simulate_samples(truth, random_poses(geometry, 60, rng), 0.02, rng)
    write_samples_csv(tmp_path / "samples.csv", samples)
    result = stewart("calibrate", "samples.csv", "-o", "cal.toml", "--json", "report.json", "--folds", "3",
                     cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for words in ("nominal parameters", "estimated (42 parameters)", "estimated (48 parameters)",
                  "improvement %", "leg6.scale", "±σ", "rank 48 of 48"):
        assert words in result.stdout
    calibrated = load_geometry(tmp_path / "cal.toml")
    before = np.sqrt(np.mean(estimation_error(truth, geometry) ** 2))
    after = np.sqrt(np.mean(estimation_error(truth, calibrated) ** 2))
    assert after < 0.5 * before
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["calibration"]["rank"] == 48 and len(report["validation"]["rows"]) == 3
    # the calibrated file is a geometry every other command takes
    again = stewart("poses", "--method", "random", "-n", "10", "--geometry", "cal.toml", "-o", "p.csv", cwd=tmp_path)
    assert again.returncode == 0, again.stderr


def test_malformed_samples_fail_cleanly_and_write_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n1,2,3,4,5,6,0,0,1800,0,0,0\n1,2,3,x,5,6,0,0,1800,0,0,0\n")
    result = stewart("calibrate", str(bad), "-o", str(tmp_path / "out.toml"), "--json", str(tmp_path / "r.json"))
    assert result.returncode == 1
    assert "line 3" in result.stderr and "column 's4'" in result.stderr and "bad.csv" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_too_few_samples_and_custom_models_in_process(geometry: Geometry, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(61)
    few = simulate_samples(geometry, random_poses(geometry, 5, rng), 0.01, rng)
    write_samples_csv(tmp_path / "few.csv", few)
    assert main(["calibrate", str(tmp_path / "few.csv"), "-o", str(tmp_path / "o.toml")]) == 1
    assert "need at least 8 samples" in capsys.readouterr().err
    truth = perturbed_geometry(geometry, 0.5, rng, "leg*.offset")
    save_geometry(geometry, tmp_path / "nominal.toml")
    write_samples_csv(tmp_path / "s.csv", simulate_samples(truth, random_poses(geometry, 30, rng), 0.01, rng))
    code = main(["calibrate", str(tmp_path / "s.csv"), "--geometry", str(tmp_path / "nominal.toml"),
                 "--model", "leg*.offset", "--robust", "--no-prior", "--folds", "3", "-o", str(tmp_path / "o.toml"),
                 "--figures", str(tmp_path / "figures")])
    out = capsys.readouterr().out
    assert code == 0 and "estimated (6 parameters)" in out and "loss soft_l1" in out
    np.testing.assert_allclose(load_geometry(tmp_path / "o.toml").offset, truth.offset, atol=0.02)
    for name in ("pose-errors.png", "corrections.png", "singular-values.png"):
        image = plt_image.imread(tmp_path / "figures" / name)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300, name
        assert float(image[..., :3].std()) > 0.05, f"{name} is blank"


def test_poses_writes_corners_and_prints_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["poses", "--method", "factorial", "-o", str(tmp_path / "f.csv")]) == 0
    assert "64 poses: noise amplification index O =" in capsys.readouterr().out
    poses, _ = read_poses_csv(tmp_path / "f.csv")
    assert poses.shape == (64, 6) and np.degrees(poses[:, 3:]).max() == pytest.approx(10.0)
    assert main(["poses", "--method", "factorial", "-n", "10", "-o", str(tmp_path / "g.csv")]) == 1
    assert "always gives the 64 corners" in capsys.readouterr().err and not (tmp_path / "g.csv").exists()


def test_study_runs_and_writes_markdown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["study", "--trials", "1", "--sets", "II", "--noise", "0.001", "--pose-sets", "1",
                 "--validation", "20", "--no-progress", "--markdown", str(tmp_path / "t.md"), "--json",
                 str(tmp_path / "t.json")])
    assert code == 0
    assert "Table 2: parameter set II" in capsys.readouterr().out
    assert "| 1 | 0.001 |" in (tmp_path / "t.md").read_text()
    assert json.loads((tmp_path / "t.json").read_text())["rows"][0]["beats_paper"] is True
