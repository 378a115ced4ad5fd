"""Trajectory files for `stewart follow --file`, and the command's refusals before anything starts."""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.follow import FileSource, FollowError, load_trajectory

HEADER = "t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg\n"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_trajectory_loads_in_mm_and_radians_from_time_zero(tmp_path: Path) -> None:
    path = write(tmp_path / "t.csv", "# a comment\n" + HEADER + "10,0,0,1800,0,0,0\n\n10.5,4,0,1800,1,0,0\n")
    times, poses = load_trajectory(path)
    np.testing.assert_allclose(times, [0.0, 0.5])
    np.testing.assert_allclose(poses[1], [4, 0, 1800, math.radians(1), 0, 0])


def test_the_file_source_interpolates_and_loops() -> None:
    times, poses = np.array([0.0, 1.0]), np.array([[0.0] * 6, [10.0, 0, 0, 0, 0, 0]])
    source = FileSource(times, poses, loop=True)
    assert source.newest() is None
    source.start(time.monotonic_ns() - 1_250_000_000)  # started 1.25 s ago: a quarter into the second pass
    sample = source.newest()
    assert sample is not None and sample.pose[0] == pytest.approx(2.5, abs=0.01) and not source.done()
    once = FileSource(times, poses)
    once.start(1)
    assert once.done(2_000_000_000) and not once.done(500_000_000)


@pytest.mark.parametrize("text, message", [
    ("", "empty"),
    ("t,x,y,z,roll,pitch,yaw\n0,0,0,0,0,0,0\n", "line 1: header"),
    (HEADER, "no samples"),
    (HEADER + "0,0,0,1800,0,0,0\n1,0,0,1800,0,0\n", "line 3: 6 values"),
    (HEADER + "0,0,0,1800,0,0,0\n,0,0,1800,0,0,0\n", "line 3: 7 values and no time"),
    (HEADER + "0,0,0,1800,0,0,0\n1,a,0,1800,0,0,0\n", "line 3: .* is not seven numbers"),
    (HEADER + "0,0,0,1800,0,0,0\n1,nan,0,1800,0,0,0\n", "line 3: a value is not finite"),
    (HEADER + "0,0,0,1800,0,0,0\n1,0,0,1800,0,0,0\n1,0,0,1800,0,0,0\n", "line 4: time 1 s does not come after 1 s"),
    (HEADER + "0,0,0,1800,0,0,0\n2,0,0,1800,0,0,0\n1,0,0,1800,0,0,0\n", "line 4: time 1 s does not come after"),
])
def test_a_bad_trajectory_is_refused_with_its_line_and_a_fix(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path / "bad.csv", text)
    with pytest.raises(FollowError, match=message) as caught:
        load_trajectory(path)
    assert "Fix:" in str(caught.value)


def test_the_command_refuses_a_bad_file_before_it_starts_anything(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path / "bad.csv", HEADER + "1,0,0,1800,0,0,0\n0,0,0,1800,0,0,0\n")
    code = main(["follow", "--file", str(path), "--sim", "-o", str(tmp_path / "run.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and err[0].startswith("error: ") and "Fix:" in err[0]
    assert not (tmp_path / "run.mcap").exists()


def test_a_port_in_use_is_one_line_with_a_fix(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        code = main(["follow", "--udp", f"127.0.0.1:{port}", "--sim", "-o", str(tmp_path / "run.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "is in use" in err[0] and "Fix:" in err[0]
    assert not (tmp_path / "run.mcap").exists()


def test_an_address_that_is_not_host_port_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["follow", "--udp", "25000", "--sim", "-o", str(tmp_path / "run.mcap")])
    assert code == 1 and "is not HOST:PORT" in capsys.readouterr().err
