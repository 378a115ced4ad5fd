"""`stewart cmm measure` against the simulated I++ server: centres within 5 µm of the hidden truth, and one
error line (nothing written) for every kind of bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from kinematics import load_geometry, transform_points
from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, checkout_pythonpath, stewart, wait_for

RNG = np.random.default_rng(7)
TRUTH = {f"B{k + 1}": RNG.uniform(-1500, 1500, 3) for k in range(4)}


def balls_toml(path: Path, error_mm: float = 2.0, radius: float = 10.0) -> Path:
    rng = np.random.default_rng(3)
    lines = []
    for k, v in TRUTH.items():
        guess = [float(g) for g in v + rng.uniform(-error_mm, error_mm, 3)]
        lines += ["[[ball]]", f'id = "{k}"', f"centre_mm = [{guess[0]!r}, {guess[1]!r}, {guess[2]!r}]",
                  f"radius_mm = {radius}", ""]
    path.write_text("\n".join(lines))
    return path


@pytest.fixture
def server() -> Iterator[IppServer]:
    with IppServer(lambda: {k: v.copy() for k, v in TRUTH.items()}, ProbeConfig(), seed=2) as srv:
        yield srv


def measure(server: IppServer, balls: Path, out: Path, *extra: str) -> int:
    return main(["cmm", "measure", "--cmm", server.url, "--balls", str(balls), "-o", str(out), "--no-progress",
                 *extra])


def test_measure_recovers_every_centre_within_5_um(server: IppServer, tmp_path: Path) -> None:
    server.inject(surface_not_found=1)
    out = tmp_path / "centres.csv"
    assert measure(server, balls_toml(tmp_path / "balls.toml"), out, "--cmm-tool", "Probe1") == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "id,x_mm,y_mm,z_mm,radius_mm,rms_um,points"
    for row in lines[1:]:
        ball, x, y, z, radius, rms, points = row.split(",")
        assert np.linalg.norm(np.array([float(x), float(y), float(z)]) - TRUTH[ball]) < 0.005
        assert abs(float(radius) - 10.0) < 0.005 and float(rms) < 2.0 and points == "5"
    assert len(lines) == 1 + len(TRUTH)
    assert server.violations == {} and server.stats.sessions_ended == 1
    assert server.errors == {"1006": 1} and server.stats.methods["ClearAllErrors"] == 2  # cleared, retried


@pytest.mark.parametrize(("text", "message"), [
    ('[[ball]]\nid = "B1"\nradius_mm = 10\n', "ball 'B1': key 'centre_mm'"),
    ('[[ball]]\nid = "B1"\ncentre_mm = [1, 2, nan]\nradius_mm = 10\n', "ball 'B1': key 'centre_mm'"),
    ('[[ball]]\nid = "B1"\ncentre_mm = [1, 2, 3]\nradius_mm = inf\n', "ball 'B1': key 'radius_mm'"),
    ('[[ball]]\nid = "B1"\ncentre_mm = [1, 2, 3]\nradius_mm = 10\n[[ball]]\nid = "B1"\ncentre_mm = [4, 5, 6]\n'
     'radius_mm = 10\n', "ball 'B1': key 'id' repeats"),
    ('[[ball]]\ncentre_mm = [1, 2, 3]\nradius_mm = 10\n', "ball 1: key 'id'"),
    ('[[ball]]\nid = "B1"\ncentre_mm = [1, 2]\nradius_mm = 10\n', "key 'centre_mm'"),
    ("[[ball]\n", "not valid TOML"),
])
def test_a_bad_balls_file_gets_one_line_and_nothing_is_written(server: IppServer, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str], text: str,
                                                               message: str) -> None:
    balls = tmp_path / "balls.toml"
    balls.write_text(text)
    out = tmp_path / "centres.csv"
    assert measure(server, balls, out) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "Fix:" in err and len(err.splitlines()) == 1
    assert not out.exists() and server.connections == 0


def test_an_unreachable_server_and_an_existing_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    balls = balls_toml(tmp_path / "balls.toml")
    out = tmp_path / "centres.csv"
    assert main(["cmm", "measure", "--cmm", "ipp://127.0.0.1:9", "--balls", str(balls), "-o", str(out),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "127.0.0.1:9" in err and "Fix:" in err and not out.exists()
    out.write_text("keep me\n")
    assert main(["cmm", "measure", "--cmm", "ipp://127.0.0.1:9", "--balls", str(balls), "-o", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_text() == "keep me\n"


def test_a_ball_not_found_writes_nothing_and_says_which(server: IppServer, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    balls = tmp_path / "balls.toml"
    balls.write_text('[[ball]]\nid = "B9"\ncentre_mm = [0, 0, 0]\nradius_mm = 10\n')
    out = tmp_path / "centres.csv"
    assert measure(server, balls, out) == 1
    err = capsys.readouterr().err
    assert "B9" in err and "1006" in err and "not written" in err and not out.exists()
    assert server.stats.sessions_ended == 1


def test_a_server_error_names_severity_number_method_and_text(server: IppServer, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    server.inject(collision=1)
    out = tmp_path / "centres.csv"
    assert measure(server, balls_toml(tmp_path / "balls.toml"), out) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: I++ server error 2504 (severity 3) in PtMeas: Collision") and "Fix:" in err
    assert not out.exists() and server.stats.sessions_ended == 1


def test_sigterm_mid_measurement_still_ends_the_session(tmp_path: Path) -> None:
    slow = IppServer(lambda: {k: v.copy() for k, v in TRUTH.items()}, ProbeConfig(probe_time_s=0.3), seed=2)
    out = tmp_path / "centres.csv"
    with slow:
        child = subprocess.Popen([sys.executable, "-m", "hil.cli", "cmm", "measure", "--cmm", slow.url, "--balls",
                                  str(balls_toml(tmp_path / "balls.toml")), "-o", str(out), "--no-progress"],
                                 cwd=REPO_ROOT, env={"PYTHONPATH": checkout_pythonpath(), "PATH": "/usr/bin:/bin"},
                                 stderr=subprocess.PIPE, text=True)
        assert wait_for(lambda: slow.stats.methods["PtMeas"] >= 2, timeout_s=60.0)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=60)
        assert wait_for(lambda: slow.stats.sessions_ended == 1, timeout_s=10.0)
    assert child.returncode == 3 and "interrupted" in err
    assert not out.exists() and slow.violations == {}
    assert "AbortE()" in [line[6:] for line in slow.received]


def test_stewart_sim_cmm_ipp_serves_the_hidden_truth_to_stewart_cmm_measure(tmp_path: Path) -> None:
    endpoints = tmp_path / "endpoints.json"
    sim = subprocess.Popen([sys.executable, "-m", "hil.cli", "sim", "--transport", "virtual", "--cmm", "ipp",
                            "--seed", "4", "--endpoints", str(endpoints), "--control-stdin"], cwd=REPO_ROOT,
                           env={"PYTHONPATH": checkout_pythonpath(), "PATH": "/usr/bin:/bin"},
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert sim.stdout is not None and sim.stdin is not None
        info = json.loads(sim.stdout.readline())
        guess = np.array(info["cmm_frame_guess"])
        rough = transform_points(np.r_[guess[:3], np.radians(guess[3:])], load_geometry(DEFAULT_GEOMETRY).balls_base)
        balls = tmp_path / "balls.toml"
        balls.write_text("".join(f'[[ball]]\nid = "B{k + 1}"\ncentre_mm = [{p[0]}, {p[1]}, {p[2]}]\nradius_mm = 10\n'
                                 for k, p in enumerate(rough.tolist())))
        out = tmp_path / "centres.csv"
        done = stewart("cmm", "measure", "--cmm", info["cmm_port"], "--balls", str(balls), "-o", str(out),
                       "--wide", "--no-progress", timeout=120)
        assert done.returncode == 0, done.stderr
        replies = []
        for call in ("true_balls", "ipp_stats"):
            sim.stdin.write(json.dumps({"call": call}) + "\n")
            sim.stdin.flush()
            replies.append(json.loads(sim.stdout.readline())["result"])
    finally:
        if sim.stdin is not None:
            sim.stdin.close()
        sim.wait(timeout=30)
    truth, stats = replies
    rows = [line.split(",") for line in out.read_text().splitlines()[1:]]
    assert len(rows) == 4
    for row in rows:
        assert np.linalg.norm(np.array([float(v) for v in row[1:4]]) - np.array(truth[row[0]])) < 0.005
    assert stats["violations"] == {} and stats["sessions_ended"] == 1
