"""The geometry file's [covariance] table: an exact round trip, and one line naming the entry when it is wrong."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kinematics import (
    PARAMETER_NAMES,
    GeometryError,
    ParameterCovariance,
    geometry_from_vector,
    load_geometry,
    parameter_indices,
    parameter_vector,
    save_geometry,
)
from tests.helpers import DEFAULT_GEOMETRY

NAMES = ("leg1.base.x", "leg1.offset", "leg2.scale")


def _covariance() -> ParameterCovariance:
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3, 3)) * np.array([0.01, 0.02, 1e-6])
    return ParameterCovariance("leg1.base.x,leg1.offset,leg2.scale", NAMES, a @ a.T, 1.25)


def _write(tmp_path: Path) -> Path:
    path = tmp_path / "cal.toml"
    save_geometry(replace(load_geometry(DEFAULT_GEOMETRY), covariance=_covariance()), path)
    return path


def test_the_covariance_round_trips_exactly(tmp_path: Path) -> None:
    again = load_geometry(_write(tmp_path)).covariance
    original = _covariance()
    assert again is not None
    assert again.names == NAMES and again.model == original.model and again.noise_scale == 1.25
    assert np.array_equal(again.matrix, original.matrix)
    assert np.array_equal(parameter_indices(again.names), [PARAMETER_NAMES.index(n) for n in NAMES])


def test_a_geometry_without_the_table_has_none_and_new_parameters_drop_it(tmp_path: Path) -> None:
    assert load_geometry(DEFAULT_GEOMETRY).covariance is None
    calibrated = load_geometry(_write(tmp_path))
    moved = geometry_from_vector(calibrated, parameter_vector(calibrated) + 0.1)
    assert moved.covariance is None  # it described other parameters


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def _error(path: Path) -> str:
    with pytest.raises(GeometryError) as caught:
        load_geometry(path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(str(path)) and "Fix:" in message
    return message


def _row_line(path: Path, row: int) -> int:
    lines = path.read_text().splitlines()
    return lines.index("matrix = [") + 1 + row


def test_an_asymmetric_matrix_names_its_row_and_line(tmp_path: Path) -> None:
    path = _write(tmp_path)
    value = repr(float(_covariance().matrix[0, 1]))
    lines = path.read_text().splitlines()
    row = _row_line(path, 1)
    lines[row - 1] = lines[row - 1].replace(value, repr(float(value) * 2), 1)
    path.write_text("\n".join(lines) + "\n")
    message = _error(path)
    assert f"line {row}" in message and "row 1" in message and "not symmetric" in message


def test_a_matrix_that_is_not_positive_semi_definite_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path)
    bad = ParameterCovariance("x", NAMES, np.diag([1.0, -0.5, 1.0]))
    save_geometry(replace(load_geometry(DEFAULT_GEOMETRY), covariance=bad), path)
    message = _error(path)
    assert "not positive semi-definite" in message and "leg1.offset" in message
    assert f"line {_row_line(path, 2)}" in message


@pytest.mark.parametrize(("old", "new", "says"), [
    ("leg2.scale\"]", "leg2.scale\", \"leg3.offset\"]", "expected 4 rows"),
    ("\"leg1.offset\"", "\"leg1.ofset\"", "'leg1.ofset' is not a parameter name"),
    ("leg2.scale\"]", "leg1.offset\"]", "listed twice"),
    ("noise_scale = 1.25", "noise_scale = -1.0", "expected a positive number"),
])
def test_bad_tables_say_which_entry(tmp_path: Path, old: str, new: str, says: str) -> None:
    path = _write(tmp_path)
    _edit(path, old, new)
    assert says in _error(path)


def test_a_non_finite_or_short_row_names_the_row(tmp_path: Path) -> None:
    path = _write(tmp_path)
    lines = path.read_text().splitlines()
    row = _row_line(path, 3)
    lines[row - 1] = re.sub(r"\[[^,]+,", "[nan,", lines[row - 1], count=1)
    path.write_text("\n".join(lines) + "\n")
    message = _error(path)
    assert "row 3" in message and "not a finite number" in message and f"line {row}" in message
    lines[row - 1] = "  [1.0, 2.0],"
    path.write_text("\n".join(lines) + "\n")
    assert "expected 3 numbers, got 2 values" in _error(path)
