"""`stewart rig check` and the same check at the start of `stewart run`, as a user runs them (subprocesses)."""

from __future__ import annotations

from pathlib import Path

from tests.drivers.rig_files import ONE_BUS, THREE_BUSES, TWO_BUSES, rig_text, write_rig
from tests.helpers import stewart


def test_one_bus_at_1000_hz_is_refused_naming_bus_a(tmp_path: Path) -> None:
    rig = write_rig(tmp_path, "one.toml", ONE_BUS)
    result = stewart("rig", "check", str(rig), "--rate", "1000")
    assert result.returncode == 1
    (line,) = result.stderr.splitlines()
    assert line.startswith('error: bus "a" would be 145.2 % loaded at 1000 Hz') and "Fix: a lower rate" in line
    assert "bus a (1000 kbit/s, legs 1, 2, 3, 4, 5, 6): 145.2 % worst case" in result.stdout
    ok = stewart("rig", "check", str(rig), "--rate", "400")
    assert ok.returncode == 0 and "58.6 % worst case" in ok.stdout and ok.stderr == ""


def test_a_split_over_buses_is_checked_per_bus(tmp_path: Path) -> None:
    two = write_rig(tmp_path, "two.toml", TWO_BUSES)
    refused = stewart("rig", "check", str(two), "--rate", "1000")
    assert refused.returncode == 1 and 'bus "a" would be 75.4 %' in refused.stderr
    accepted = stewart("rig", "check", str(two), "--rate", "1000", "--bus-budget", "80")
    assert accepted.returncode == 0, accepted.stderr
    assert "bus a (1000 kbit/s, legs 1, 2, 3): 75.4 % worst case" in accepted.stdout
    assert "bus b (1000 kbit/s, legs 4, 5, 6): 75.4 % worst case" in accepted.stdout
    three = stewart("rig", "check", str(write_rig(tmp_path, "three.toml", THREE_BUSES)), "--rate", "1000")
    assert three.returncode == 0 and three.stdout.count("52.1 % worst case") == 3


def test_run_refuses_a_rate_over_the_budget_before_anything_starts_and_a_bad_bus_is_one_line(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    result = stewart("run", "--sim", "--rate", "1000", "-o", str(log), "--realtime", "0", "--no-progress")
    assert result.returncode == 1
    (line,) = result.stderr.splitlines()
    assert line.startswith('error: bus "a" would be 145.2 % loaded at 1000 Hz') and "second bus" in line
    assert "145.2 % worst case" in result.stdout and not log.exists()
    bad = write_rig(tmp_path, "bad.toml", rig_text(["a", "a", "a", "b", "b", "b"], ["a"]))
    result = stewart("rig", "check", str(bad))
    assert result.returncode == 1 and len(result.stderr.splitlines()) == 1
    assert "[[rig.leg]] 4 bus = 'b' is not a bus of the file" in result.stderr
