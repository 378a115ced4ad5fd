"""Reliability, bad files: every malformed geometry TOML, poses CSV or samples CSV gets an error naming the file,
the line and the fix; and no output file is ever half-written (temp file + rename, checked under SIGKILL).
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from calibration.errors import SampleFormatError
from calibration.samples import read_poses_csv, read_samples_csv
from hil.run import check_plan, load_plan
from kinematics import GeometryError, load_geometry
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT

GOOD_TOML = DEFAULT_GEOMETRY.read_text()
GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def nth_leg_line(key: str, leg: int) -> str:
    """The exact line `key = ...` of leg `leg` (1-based) in the shipped geometry."""
    blocks = GOOD_TOML.split("[[leg]]")
    return next(line for line in blocks[leg].splitlines() if line.strip().startswith(f"{key} ="))


def in_leg(leg: int, old: str, new: str) -> str:
    """The shipped geometry with `old` replaced by `new` in the [[leg]] table number `leg` (1-based) only."""
    blocks = GOOD_TOML.split("[[leg]]")
    assert old in blocks[leg]
    blocks[leg] = blocks[leg].replace(old, new, 1)
    return "[[leg]]".join(blocks)


def drop_last_leg(text: str) -> str:
    """The shipped geometry with its sixth [[leg]] table removed."""
    head, *legs = text.split("[[leg]]")
    _last, rest = legs[-1].split("[workspace]")
    return head + "[[leg]]".join(["", *legs[:-1]]) + "\n[workspace]" + rest


def line_of(text: str, fragment: str) -> int:
    """1-based line of the first line containing `fragment`."""
    return next(k for k, line in enumerate(text.splitlines(), 1) if fragment in line)


GEOMETRY_CASES: dict[str, tuple[str, str, str]] = {
    # name -> (file text, expected message fragment, text of the line the error must name ("" = from TOML))
    "syntax error": (GOOD_TOML.replace("offset = 1450.0", "offset = 14 50.0", 1), "not valid TOML", ""),
    "five legs, six expected": (drop_last_leg(GOOD_TOML), "expected exactly 6 [[leg]] tables, found 5", "[[leg]]"),
    "missing key": (in_leg(3, nth_leg_line("offset", 3) + "\n", ""), "key 'leg[3].offset': missing",
                    "[[leg]]"),
    "NaN": (in_leg(2, nth_leg_line("offset", 2), "offset = nan"), "leg[2].offset': nan is not finite",
            "offset = nan"),
    "scale as a percentage": (in_leg(4, nth_leg_line("scale", 4), "scale = 0.5"),
                              "not a percentage", "scale = 0.5"),
    "angles in radians where degrees are expected": (
        GOOD_TOML.replace("max = [200.0, 200.0, 1950.0, 10.0, 10.0, 10.0]", "max = [200.0, 200.0, 1950.0, 90.0, 90.0, 90.0]"),
        "angles are in degrees", "[workspace]"),
    "wrong type": (GOOD_TOML.replace(nth_leg_line("stroke", 1), 'stroke = "0..1180"', 1),
                   "leg[1].stroke': expected a list of 2 numbers", 'stroke = "0..1180"'),
}


@pytest.mark.parametrize("case", list(GEOMETRY_CASES))
def test_a_malformed_geometry_names_file_line_and_fix(tmp_path: Path, case: str) -> None:
    text, fragment, line_text = GEOMETRY_CASES[case]
    assert text != GOOD_TOML
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(GeometryError) as error:
        load_geometry(path)
    message = str(error.value)
    assert message.startswith(str(path)) and fragment in message and "Fix:" in message, message
    line = re.search(r"line (\d+)", message)
    assert line is not None, f"no line number in: {message}"
    if line_text == "[[leg]]":  # the table whose key is wrong or missing, or the first leg for a count
        assert text.splitlines()[int(line.group(1)) - 1].strip() in ("[[leg]]", "[workspace]"), message
    elif line_text:
        assert line_text in text.splitlines()[int(line.group(1)) - 1], message


SAMPLE_HEADER = "s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw"
SAMPLE_ROW = "100,200,300,400,500,600,0,0,1800,0,0,0"
CSV_CASES: dict[str, tuple[str, str, int, str]] = {
    # name -> (samples CSV text, expected fragment, line, column)
    "five legs, six expected": ("s1,s2,s3,s4,s5,x,y,z,roll,pitch,yaw\n100,200,300,400,500,0,0,1800,0,0,0\n",
                                "missing column", 1, "s6"),
    "a row with five readings": (f"{SAMPLE_HEADER}\n{SAMPLE_ROW}\n100,200,300,400,500,0,0,1800,0,0,0\n",
                                 "the row has 11 fields, the header 12", 3, ""),
    "NaN": (f"{SAMPLE_HEADER}\n{SAMPLE_ROW}\n100,200,nan,400,500,600,0,0,1800,0,0,0\n", "not a finite number", 3,
            "s3"),
    "a unit in the number": (f"{SAMPLE_HEADER}\n100mm,200,300,400,500,600,0,0,1800,0,0,0\n", "is not a number", 2,
                             "s1"),
    "empty file": ("", "the file is empty", 1, ""),
    "a column twice": (f"{SAMPLE_HEADER},s1\n{SAMPLE_ROW},1\n", "the column appears twice", 1, "s1"),
}


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_a_malformed_samples_csv_names_file_line_column_and_fix(tmp_path: Path, case: str) -> None:
    text, fragment, line, column = CSV_CASES[case]
    path = tmp_path / "samples.csv"
    path.write_text(text)
    with pytest.raises(SampleFormatError) as error:
        read_samples_csv(path)
    message = str(error.value)
    assert message.startswith(f"{path}, line {line}") and fragment in message and "Fix:" in message, message
    assert error.value.line == line and error.value.column == column


def test_a_malformed_poses_csv_names_file_line_and_fix(tmp_path: Path) -> None:
    path = tmp_path / "poses.csv"
    path.write_text("x,y,z,roll,pitch\n1,2,1800,0,0\n")
    with pytest.raises(SampleFormatError, match=r"line 1, column 'yaw': missing column\. Fix:"):
        read_poses_csv(path)
    path.write_text("x,y,z,roll,pitch,yaw\n0,0,1800,0,0,0\n0,0,inf,0,0,0\n")
    with pytest.raises(SampleFormatError, match=r"line 3, column 'z': 'inf' is not a finite number"):
        load_plan(path)
    path.write_text("x,y,z,roll,pitch,yaw,pose_id\n0,0,1800,0,0,0,4\n0,0,1800,0,0,0,4\n")
    with pytest.raises(ValueError, match=r"pose_id values repeat\. Fix"):
        load_plan(path)


def test_a_poses_plan_in_the_wrong_units_is_refused_before_anything_starts(tmp_path: Path) -> None:
    path = tmp_path / "metres.csv"
    path.write_text("x,y,z,roll,pitch,yaw\n# the plan, in metres by mistake\n0,0,1.8,0,0,0\n0.1,0,1.75,0,0,0\n")
    poses, _ = load_plan(path)
    with pytest.raises(ValueError, match=r"metres\.csv, line 3: pose 1: target outside the workspace.*z = 1\.800"
                                         r".*Fix: .*mm and degrees") as error:
        check_plan(path, poses, GEOMETRY)
    assert "metres or radians" in str(error.value)
    result = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--sim", "--poses", str(path), "-o",
                             str(tmp_path / "run.mcap"), "--realtime", "0"], capture_output=True, text=True,
                            timeout=60, cwd=REPO_ROOT)
    assert result.returncode == 1 and "line 3" in result.stderr
    assert not (tmp_path / "run.mcap").exists()  # nothing started, nothing written


WRITER = """
import sys, itertools
from pathlib import Path
import numpy as np
from calibration.samples import SampleSet, write_samples_csv
from kinematics import load_geometry, save_geometry, geometry_to_toml
import dataclasses
g = load_geometry(sys.argv[1])
a, b = g, dataclasses.replace(g, name="other-" + "x" * 20000)  # long: many write() calls per file
rng = np.random.default_rng(0)
sa = SampleSet(rng.uniform(0, 1000, (400, 6)), rng.normal(0, 1, (400, 6)))
sb = SampleSet(rng.uniform(0, 1000, (900, 6)), rng.normal(0, 1, (900, 6)))
folder = Path(sys.argv[2])
print("ready", flush=True)
for k in itertools.count():
    save_geometry(a if k % 2 else b, folder / "rig.toml")
    write_samples_csv(folder / "samples.csv", sa if k % 2 else sb)
"""


def test_outputs_are_whole_even_when_the_writer_is_killed_mid_write(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(GOOD_TOML)
    (tmp_path / "samples.csv").write_text(f"{SAMPLE_HEADER}\n{SAMPLE_ROW}\n")
    kills = 0
    for k in range(8):
        process = subprocess.Popen([sys.executable, "-c", WRITER, str(DEFAULT_GEOMETRY), str(tmp_path)],
                                   stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT)
        assert process.stdout is not None and process.stdout.readline().strip() == "ready"
        time.sleep(0.05 + 0.037 * k)
        process.send_signal(signal.SIGKILL)
        process.wait(10)
        process.stdout.close()
        kills += 1
        geometry = load_geometry(tmp_path / "rig.toml")  # whole: parses, one of the written versions
        assert geometry.name in ("default", "other-" + "x" * 20000)
        assert len(read_samples_csv(tmp_path / "samples.csv")) in (1, 400, 900)
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp"))
    assert kills == 8
    assert all(name.startswith((".rig.toml.", ".samples.csv.")) for name in leftovers)  # hidden temp files only
