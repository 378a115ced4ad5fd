"""`stewart run`, `export`, `calibrate RUN.mcap` and `demo` as a user runs them: subprocesses on the embedded sim."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from hil.log import format as fmt
from hil.log.can_export import frames_from_log, read_can_log
from hil.loop.states import ControllerConfig
from hil.loop.trajectory import plan_move
from hil.view.figures import CALIBRATION_FIGURES
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, samples_logged, stewart, stewart_here

NOMINAL = load_geometry(DEFAULT_GEOMETRY)


def write_poses(path: Path, rows: Sequence[Sequence[float]]) -> Path:
    path.write_text("x,y,z,roll,pitch,yaw,pose_id\n" + "".join(
        ",".join(str(v) for v in row) + f",{10 + i}\n" for i, row in enumerate(rows)))
    return path


# The tests share two cores with whatever else runs: a stale bound a loaded machine cannot trip by accident
# (host stalls are ridden through by the controller itself; no fault is reset, no run retried).
TOLERANT = ("--stale-cycles", "50")
FOUR = [[0, 0, 1800, 0, 0, 0], [100, -50, 1750, 3, -2, 5], [-120, 80, 1880, -4, 5, -3], [50, 150, 1700, 6, 2, -6]]


def test_help_of_every_hil_command() -> None:
    top = stewart_here("--help")
    assert top.returncode == 0 and all(c in top.stdout for c in ("run", "demo", "export", "calibrate", "sim"))
    for command in ("run", "follow", "demo", "export", "rig"):
        result = stewart_here(command, "--help")
        assert result.returncode == 0 and "usage: stewart " + command in result.stdout


def test_run_export_and_calibrate_from_the_log(tmp_path: Path) -> None:
    poses = write_poses(tmp_path / "poses.csv", FOUR)
    log = tmp_path / "run.mcap"
    run = stewart("run", "--sim", "--poses", str(poses), "-o", str(log), "--no-progress", *TOLERANT)
    assert run.returncode == 0, run.stderr
    assert "4 samples (0 carried over), 0 skipped" in run.stdout
    assert fmt.read_log(log).complete
    # the bus budget of our own legs at the default 400 Hz, before the run and in its summary
    assert "bus a (1000 kbit/s, legs 1, 2, 3, 4, 5, 6): 58.6 % worst case" in run.stdout
    assert "bus load (worst-case stuffing): bus a 58.6 % computed, " in run.stdout
    loads = [m.payload["buses"] for m in fmt.read_log(log, [fmt.TOPIC_BUS_LOAD]).topic(fmt.TOPIC_BUS_LOAD)]
    assert loads and all(b[0]["bus"] == "a" and b[0]["computed_pct"] == 58.6 for b in loads)
    assert 0.5 * 58.6 < max(b[0]["measured_pct"] for b in loads) < 1.05 * 58.6
    export = stewart("export", str(log), "--csv", str(tmp_path / "samples.csv"))
    assert export.returncode == 0, export.stderr
    with open(tmp_path / "samples.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["pose_id"] for r in rows] == ["10", "11", "12", "13"]
    np.testing.assert_allclose([float(rows[1][k]) for k in ("x", "y", "z", "roll")], [100, -50, 1750, 3], atol=5.0)
    frames = frames_from_log(fmt.read_log(log))
    assert {m.arbitration_id for m in frames} >= {0x080, *range(0x181, 0x187)}  # SYNC and six encoder TPDOs
    for suffix in (".blf", ".log"):
        can_export = stewart("export", str(log), "--can", str(tmp_path / f"frames{suffix}"))
        assert can_export.returncode == 0, can_export.stderr
        back = read_can_log(tmp_path / f"frames{suffix}")
        assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in frames]
    calibrate = stewart("calibrate", str(log), "--model", "leg*.offset", "-o", str(tmp_path / "cal.toml"))
    assert calibrate.returncode == 0, calibrate.stderr + calibrate.stdout
    assert "cross-validation skipped" in calibrate.stdout  # 4 samples: too few folds for the 42/48 tables
    assert load_geometry(tmp_path / "cal.toml").offset.shape == (6,)


def test_run_refuses_missing_targets_and_bad_poses(tmp_path: Path) -> None:
    no_target = stewart_here("run", "-o", str(tmp_path / "x.mcap"))
    assert no_target.returncode == 2 and "--sim" in no_target.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z,roll,pitch\n1,2,3,4,5\n")
    result = stewart_here("run", "--sim", "--poses", str(bad), "-o", str(tmp_path / "x.mcap"), "--realtime", "0")
    assert result.returncode == 1 and str(bad) in result.stderr and "yaw" in result.stderr
    assert not (tmp_path / "x.mcap").exists()
    metres = write_poses(tmp_path / "metres.csv", [[0, 0, 1.8, 0, 0, 0]])  # metres, not mm
    result = stewart_here("run", "--sim", "--poses", str(metres), "-o", str(tmp_path / "x.mcap"), "--realtime", "0")
    assert result.returncode == 1 and f"{metres}, line 2" in result.stderr and "outside the workspace" in result.stderr
    assert not (tmp_path / "x.mcap").exists()
    for option, value, error in (("--speed", "0", "--speed must be within (0, 1]"),
                                 ("--speed", "1.5", "--speed must be within (0, 1]"),
                                 ("--time-scale", "0.5", "--time-scale must be within 1..100")):
        result = stewart_here("run", "--sim", option, value, "-o", str(tmp_path / "x.mcap"))
        assert result.returncode == 2 and error in result.stderr, result.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_slowed_and_at_speed_configurations_keep_their_meaning() -> None:
    base = ControllerConfig()
    slow = base.slowed(4.0)
    assert (slow.heartbeat_timeout_s, slow.all_stale_timeout_s, slow.max_stall_s) == pytest.approx(
        (4 * base.heartbeat_timeout_s, 4 * base.all_stale_timeout_s, 4 * base.max_stall_s))
    assert (slow.rate_hz, slow.stale_cycles, slow.tracking_error_mm) == (base.rate_hz, base.stale_cycles,
                                                                         base.tracking_error_mm)
    half = base.at_speed(0.5)
    np.testing.assert_allclose(half.limits.velocity, base.limits.velocity / 2)
    np.testing.assert_allclose(half.limits.acceleration, base.limits.acceleration / 4)
    assert (half.limits.leg_velocity, half.limits.leg_acceleration) == (base.limits.leg_velocity / 2,
                                                                        base.limits.leg_acceleration / 4)
    geometry = load_geometry(DEFAULT_GEOMETRY)
    target = geometry.home + np.array([40.0, 0, 30.0, 0, 0, 0.02])
    full, slower = (plan_move(geometry, geometry.home, target, c.limits) for c in (base, half))
    assert slower.duration == pytest.approx(2 * full.duration)  # the same path, twice the time
    with pytest.raises(ValueError, match="outside"):
        base.at_speed(0.0)


def test_sigint_stops_the_platform_and_closes_the_log(tmp_path: Path) -> None:
    poses = write_poses(tmp_path / "poses.csv", FOUR * 3)
    log = tmp_path / "run.mcap"
    process = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--sim", "--poses", str(poses), "-o", str(log),
                                "--no-progress", *TOLERANT],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if samples_logged(log) >= 1:
            break
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 3, err
    assert "interrupted" in err and "--resume" in err
    contents = fmt.read_log(log)
    assert contents.complete  # footer written: the log was closed cleanly
    taken = len(contents.topic(fmt.TOPIC_SAMPLES))
    assert 1 <= taken < 12
    events = [m.payload["message"] for m in contents.topic(fmt.TOPIC_EVENTS)]
    assert any("SIGINT received" in e for e in events)


def test_demo_writes_every_promised_file(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = stewart("demo", "--poses", "10", "--validation", "1", "--out", str(out), "--no-progress", timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("run.mcap", "truth.toml", "calibrated-42.toml", "calibrated-48.toml", "report.json",
                 "pose-errors.png", *(f"figures-{m}/{f}" for m in ("42", "48") for f in CALIBRATION_FIGURES)):
        assert (out / name).stat().st_size > 0, name
    report = json.loads((out / "report.json").read_text())
    assert report["samples"] == 10 and report["transport"] == "slcan-pty, separate process"
    assert report["position_rms_ratio_48"] < 0.1
    assert "improvement %" in result.stdout and (out / "pose-errors.png").read_bytes()[:4] == b"\x89PNG"
    assert load_geometry(out / "calibrated-48.toml").name.endswith("calibrated")
    assert os.path.getsize(out / "run.mcap") > 10_000
