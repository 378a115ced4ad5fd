"""A user's files are safe: no command replaces its input or an existing result unasked, and every bad input
gets one `error:` line with the fix, never a traceback. Inputs are compared byte for byte afterwards."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.poses import random_poses
from calibration.samples import SampleSet, write_samples_csv
from calibration.simulate import perturbed_geometry, simulate_samples
from hil.cli import main
from hil.log import format as fmt
from kinematics import inverse_kinematics, load_geometry
from kinematics.pose import pose_from_display
from tests.drivers.rig_files import rig_text
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, samples_logged, stewart, wait_for

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def samples_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 simulated samples of a perturbed rig, as a CSV."""
    rng = np.random.default_rng(3)
    truth = perturbed_geometry(GEOMETRY, 0.3, rng)
    path = tmp_path_factory.mktemp("samples") / "samples.csv"
    write_samples_csv(path, simulate_samples(truth, random_poses(GEOMETRY, 30, rng), 0.005, rng))
    return path


def run_main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """`stewart ARGS` in this process: (exit code, stdout, stderr); argparse's own exits count as their code."""
    try:
        code = main(list(args))
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def refuses(capsys: pytest.CaptureFixture[str], kept: Path, *args: str) -> str:
    """Run a command that must refuse, and check that `kept` is unchanged byte for byte; returns stderr."""
    before = digest(kept)
    code, _, err = run_main(capsys, *args)
    assert code == 1, err
    assert err.startswith("error: ") and "Fix:" in err and err.count("\n") == 1, err
    assert digest(kept) == before
    return err


def test_calibrate_never_writes_over_its_own_samples(tmp_path: Path, samples_csv: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "samples.csv"
    copy.write_bytes(samples_csv.read_bytes())
    err = refuses(capsys, copy, "calibrate", str(copy), "-o", str(copy), "--folds", "0")
    assert "would replace the input" in err
    link = tmp_path / "link.csv"
    link.symlink_to(copy)
    hard = tmp_path / "hard.csv"
    os.link(copy, hard)
    for other_name in (link, hard, tmp_path / "." / "samples.csv"):
        assert "would replace the input" in refuses(capsys, copy, "calibrate", str(copy), "-o", str(other_name),
                                                    "--folds", "0", "--force")


def test_an_existing_result_needs_force(tmp_path: Path, samples_csv: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    result = tmp_path / "cal.toml"
    result.write_text("# a calibration from last week\n")
    err = refuses(capsys, result, "calibrate", str(samples_csv), "-o", str(result), "--folds", "0",
                  "--model", "leg*.offset")
    assert "already exists" in err and "--force" in err
    code, _, err = run_main(capsys, "calibrate", str(samples_csv), "-o", str(result), "--folds", "0",
                         "--model", "leg*.offset", "--force")
    assert code == 0, err
    assert load_geometry(result).offset.shape == (6,)


def test_export_and_poses_never_write_over_their_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + b"not really a campaign, but the user's file" * 100)
    assert "would replace the input" in refuses(capsys, log, "export", str(log), "--csv", str(log))
    geometry = tmp_path / "g.toml"
    geometry.write_bytes(DEFAULT_GEOMETRY.read_bytes())
    assert "would replace the input" in refuses(capsys, geometry, "poses", "--method", "random", "-n", "10",
                                                "--geometry", str(geometry), "-o", str(geometry), "--force")


def test_run_refuses_an_existing_log_and_offers_resume_or_force(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.mcap"
    log.write_bytes(b"a finished 120-pose campaign")
    err = refuses(capsys, log, "run", "--sim", "-o", str(log), "--realtime", "0", "--no-progress")
    assert f"--resume {log}" in err and "--force" in err


def test_demo_refuses_a_folder_with_an_earlier_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "report.json").write_text("{}")
    err = refuses(capsys, tmp_path / "report.json", "demo", "--out", str(tmp_path), "--no-progress")
    assert "report.json" in err and "--force" in err


def test_negative_values_are_accepted_after_every_numeric_option(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_main(capsys, "ik", "--pose", "-12.5,-3,1900,-1,-2,-3", "--json")
    assert code == 0, err
    shown = json.loads(out)["readings_mm"]
    expected = inverse_kinematics(GEOMETRY, pose_from_display([-12.5, -3, 1900, -1, -2, -3])).readings[0]
    np.testing.assert_allclose(shown, expected, rtol=0, atol=1e-9)
    code, out, err = run_main(capsys, "fk", "--readings", ",".join(str(v) for v in expected), "--guess",
                              "-10,-1,1890,-0.5,-1,-2", "--json")
    assert code == 0, err
    pose = json.loads(out)["pose"]
    np.testing.assert_allclose([pose[k] for k in ("x", "y", "z", "roll", "pitch", "yaw")],
                               [-12.5, -3, 1900, -1, -2, -3], atol=1e-6)


BAD_GEOMETRY = DEFAULT_GEOMETRY.read_text().replace("offset = 1450.0", "offset = 14 50.0", 1)


def bad_inputs(tmp: Path, samples_csv: Path) -> dict[str, list[str]]:
    """Every command with inputs a user gets wrong; add a row whenever a new input reaches a command."""
    (tmp / "empty.mcap").write_bytes(b"")
    (tmp / "notes.mcap").write_text("measured on Tuesday\n")
    (tmp / "bad.toml").write_text(BAD_GEOMETRY)
    (tmp / "notes.txt").write_text("s1,s2\n")
    (tmp / "broken.csv").write_text("s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw\n1,2,3,x,5,6,0,0,1800,0,0,0\n")
    rng = np.random.default_rng(0)
    one = simulate_samples(GEOMETRY, random_poses(GEOMETRY, 1, rng), 0.005, rng)
    write_samples_csv(tmp / "one-pose.csv", SampleSet(np.repeat(one.readings, 100, 0), np.repeat(one.poses, 100, 0)))
    (tmp / "metres.csv").write_text("x,y,z,roll,pitch,yaw\n0,0,1.8,0,0,0\n")
    (tmp / "back.csv").write_text("t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg\n1,0,0,1800,0,0,0\n0,0,0,1800,0,0,0\n")
    (tmp / "balls.toml").write_text('[[ball]]\nid = "B1"\ncentre_mm = [0, 0, 0]\nradius_mm = 10\n')
    (tmp / "no-radius.toml").write_text('[[ball]]\nid = "B1"\ncentre_mm = [0, 0, 0]\n')
    (tmp / "bus-c.toml").write_text(rig_text(["a", "a", "a", "c", "c", "c"], ["a", "b"]))
    out = str(tmp / "out.toml")
    return {
        "ik, bad geometry": ["ik", "--geometry", str(tmp / "bad.toml"), "--pose", "0,0,1800,0,0,0"],
        "ik, missing geometry": ["ik", "--geometry", str(tmp / "none.toml"), "--pose", "0,0,1800,0,0,0"],
        "fk, unreachable readings": ["fk", "--readings", "500,500,500,500,500,5000"],
        "calibrate, empty log": ["calibrate", str(tmp / "empty.mcap"), "-o", out],
        "calibrate, text as log": ["calibrate", str(tmp / "notes.mcap"), "-o", out],
        "calibrate, unknown suffix": ["calibrate", str(tmp / "notes.txt"), "-o", out],
        "calibrate, missing file": ["calibrate", str(tmp / "none.csv"), "-o", out],
        "calibrate, malformed csv": ["calibrate", str(tmp / "broken.csv"), "-o", out],
        "calibrate, one pose a hundred times": ["calibrate", str(tmp / "one-pose.csv"), "-o", out],
        "calibrate, bad geometry": ["calibrate", str(samples_csv), "--geometry", str(tmp / "bad.toml"), "-o", out],
        "export, empty log": ["export", str(tmp / "empty.mcap"), "--csv", str(tmp / "s.csv")],
        "export, text as log": ["export", str(tmp / "notes.mcap"), "--csv", str(tmp / "s.csv")],
        "poses, bad geometry": ["poses", "--method", "random", "--geometry", str(tmp / "bad.toml"), "-o",
                                str(tmp / "p.csv")],
        "poses, factorial of ten": ["poses", "--method", "factorial", "-n", "10", "-o", str(tmp / "p.csv")],
        "study, bad geometry": ["study", "--geometry", str(tmp / "bad.toml"), "--trials", "1", "--no-progress"],
        "run, poses in metres": ["run", "--sim", "--poses", str(tmp / "metres.csv"), "-o", str(tmp / "r.mcap"),
                                 "--realtime", "0", "--no-progress"],
        "run, missing poses": ["run", "--sim", "--poses", str(tmp / "none.csv"), "-o", str(tmp / "r.mcap"),
                               "--realtime", "0", "--no-progress"],
        "run, resume of a text file": ["run", "--sim", "--resume", str(tmp / "notes.mcap"), "--realtime", "0",
                                       "--no-progress", "--force"],
        "run, unreachable CMM": ["run", "--can-interface", "virtual", "--can-channel", "nobody-here", "--cmm",
                                 str(tmp / "no-such-port"), "-o", str(tmp / "r.mcap"), "--realtime", "0",
                                 "--no-progress"],
        "run, unreachable I++ CMM": ["run", "--can-interface", "virtual", "--can-channel", "nobody-here-ipp",
                                     "--cmm", "ipp://127.0.0.1:9", "--cmm-frame", "0,0,0,0,0,0", "-o",
                                     str(tmp / "r.mcap"), "--realtime", "0", "--no-progress"],
        "run, a rate over the bus budget": ["run", "--sim", "--rate", "1000", "-o", str(tmp / "r.mcap"), "--realtime",
                                            "0", "--no-progress"],
        "rig check, a rate over the bus budget": ["rig", "check", "--rate", "1000"],
        "rig check, an unknown bus": ["rig", "check", str(tmp / "bus-c.toml")],
        "follow, times going back": ["follow", "--sim", "--file", str(tmp / "back.csv"), "-o", str(tmp / "f.mcap")],
        "follow, unreachable CAN": ["follow", "--can-interface", "no-such-interface", "--can-channel", "x",
                                    "--udp", "127.0.0.1:0", "-o", str(tmp / "f.mcap"), "--realtime", "0"],
        "cmm measure, unreachable": ["cmm", "measure", "--cmm", "ipp://127.0.0.1:9", "--balls",
                                     str(tmp / "balls.toml"), "-o", str(tmp / "c.csv"), "--no-progress"],
        "cmm measure, a ball without radius": ["cmm", "measure", "--cmm", "ipp://127.0.0.1:9", "--balls",
                                               str(tmp / "no-radius.toml"), "-o", str(tmp / "c.csv")],
    }


def test_every_bad_input_gets_one_error_line_and_no_traceback(tmp_path: Path, samples_csv: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    for name, args in bad_inputs(tmp_path, samples_csv).items():
        code, _, err = run_main(capsys, *args)
        assert code == 1, f"{name}: exit {code}: {err}"
        assert "Traceback" not in err and err.startswith("error: "), f"{name}: {err}"
        assert len(err) < 600 and err.count("\n") == 1, f"{name}: not one short line: {err}"
        assert not (tmp_path / "out.toml").exists(), name


def test_a_bad_input_in_a_subprocess_prints_no_traceback(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    result = stewart("calibrate", str(tmp_path / "empty.mcap"), "-o", str(tmp_path / "o.toml"), timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: ") and "empty.mcap" in result.stderr


def test_sigterm_stops_like_sigint(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    process = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--sim", "-o", str(log), "--realtime", "0",
                                "--no-progress"], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)
    try:
        assert wait_for(lambda: samples_logged(log) >= 1, 120, poll_s=0.1)
        os.killpg(process.pid, signal.SIGTERM)  # as `timeout` and process managers do: the whole group
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 3, err
    assert "SIGTERM" in err and f"--resume {log}" in err and "Traceback" not in err
    assert fmt.read_log(log).complete
