"""`stewart ik` / `stewart fk` in a subprocess: help, a round trip, JSON output and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from tests.helpers import stewart, stewart_here


def test_help_lists_the_subcommands() -> None:
    result = stewart_here("--help")
    assert result.returncode == 0 and "ik" in result.stdout and "fk" in result.stdout
    assert "--readings" in stewart_here("fk", "--help").stdout


def test_ik_then_fk_round_trips_through_subprocesses() -> None:
    pose = [25.0, -40.0, 1710.0, 2.5, -3.0, 4.0]
    ik = stewart("ik", "--pose", ",".join(map(str, pose)), "--json")
    assert ik.returncode == 0, ik.stderr
    readings = json.loads(ik.stdout)["readings_mm"]
    fk = stewart("fk", "--readings", ",".join(repr(r) for r in readings), "--json")
    assert fk.returncode == 0, fk.stderr
    got = json.loads(fk.stdout)["pose"]
    np.testing.assert_allclose([got[a] for a in ("x", "y", "z", "roll", "pitch", "yaw")], pose, atol=1e-8)


def test_unreachable_pose_exits_1_and_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ik", "--pose", "0,0,3000,0,0,0"]) == 1
    captured = capsys.readouterr()
    assert "OUTSIDE stroke" in captured.out and "not reachable" in captured.err


def test_out_of_stroke_readings_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fk", "--readings", "500,500,500,500,500,5000"]) == 1
    assert "leg 6 reads 5000.000 mm" in capsys.readouterr().err


def test_bad_geometry_and_bad_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "g.toml"
    bad.write_text("name = 'x'\n")
    assert main(["ik", "--geometry", str(bad), "--pose", "0,0,1800,0,0,0"]) == 1
    assert str(bad) in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["ik", "--pose", "0,0,1800"])
    assert "six" in capsys.readouterr().err
