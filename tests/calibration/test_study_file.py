"""A study file's run: its table, tables and plot; an interrupted run resumes to the same bytes; a changed study
does not reuse old trials; bad files get one line that says what to fix."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from calibration.errors import CalibrationError
from calibration.study.study_file import load_study_file, study_hash
from hil.cli import main
from tests.helpers import REPO_ROOT

TINY = """
[study]
trials = 3
seed = 4
validation_poses = 20
noise_variances = [0.01]
[parameter_sets]
II = 0.1
wide = 0.5
[pose_sets]
1 = { method = "factorial" }
7 = { method = "random", count = 40 }
"""


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def run(*args: str) -> int:
    return main(["study", *args, "--no-progress"])


@pytest.mark.slow
def test_a_study_file_writes_its_table_tables_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = write(tmp_path / "tiny.toml", TINY)
    assert run("--file", str(study), "--out", str(tmp_path / "out")) == 0
    out = tmp_path / "out"
    lines = (out / "results.csv").read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("parameter_set,deviation_variance,pose_set,method,poses,noise_variance,trials")
    assert len(lines) == 1 + 2 * 2  # sets x pose sets x noise levels
    row = dict(zip(lines[0].split(","), lines[1].split(","), strict=True))
    assert row["parameter_set"] == "II" and row["method"] == "factorial" and float(row["paper_position_reduction"]) == 37
    custom = dict(zip(lines[0].split(","), lines[-1].split(","), strict=True))
    assert custom["parameter_set"] == "wide" and custom["poses"] == "40"
    assert math.isnan(float(custom["paper_position_reduction"]))
    text = (out / "tables.md").read_text(encoding="utf-8")
    assert "### Table 2: parameter set II" in text and "### Table 4: parameter set wide" in text
    assert "rows with reductions ≥ the paper's: 1 of 1" in text
    assert (out / "reduction.png").read_bytes().startswith(b"\x89PNG")
    header = json.loads((out / "trials.jsonl").read_text(encoding="utf-8").splitlines()[0])
    assert header["format"] == "stewart-study-trials/1" and len(header["study"]) == 64
    assert run("--file", str(study), "--out", str(out)) == 1
    assert "--resume" in capsys.readouterr().err


@pytest.mark.slow
def test_an_interrupted_study_resumes_to_the_same_bytes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = write(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "out"
    assert run("--file", str(study), "--out", str(out)) == 0
    whole = (out / "results.csv").read_bytes()
    journal = (out / "trials.jsonl").read_text(encoding="utf-8").splitlines(keepends=True)
    assert len(journal) == 1 + 2 * 3
    torn = journal[3][: len(journal[3]) // 2]  # the trial being written when the study stopped
    (out / "trials.jsonl").write_text("".join(journal[:3]) + torn, encoding="utf-8")
    capsys.readouterr()
    assert run("--file", str(study), "--out", str(out), "--resume") == 0
    assert "resuming: 2 of 6 trials already in" in capsys.readouterr().out
    assert (out / "results.csv").read_bytes() == whole
    assert len((out / "trials.jsonl").read_text(encoding="utf-8").splitlines()) == 1 + 6
    # more trials reuse the old ones (their seeds do not depend on the count); another noise level does not
    assert study_hash(load_study_file(study), "g") == study_hash(
        load_study_file(write(tmp_path / "more.toml", TINY.replace("trials = 3", "trials = 9"))), "g")
    write(study, TINY.replace("[0.01]", "[0.001]"))
    assert run("--file", str(study), "--out", str(out), "--resume") == 1
    assert "holds the trials of another study" in capsys.readouterr().err


@pytest.mark.parametrize(("text", "message"), [
    ("[study]\ntrails = 3\n", "unknown keys study.trails"),
    ('[pose_sets]\n1 = { method = "sobol" }\n', "method = one of factorial, random, coordinate-exchange"),
    ("[parameter_sets]\nI = -1\n", "deviation variances > 0"),
    ('[study]\ngeometry = "nowhere.toml"\n', "neither beside the study file nor shipped"),
    ("[study\n", "not valid TOML"),
])
def test_bad_study_files_say_what_to_fix(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(CalibrationError, match=message):
        load_study_file(write(tmp_path / "bad.toml", text))


def test_the_shipped_200_trial_study_is_the_papers_at_ten_times_the_trials() -> None:
    spec = load_study_file(REPO_ROOT / "configs" / "study-200.toml")
    assert spec.trials == 200 and spec.rows() == 48
    assert spec.geometry is not None and Path(spec.geometry).name == "default.toml"
