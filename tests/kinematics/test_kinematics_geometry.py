"""The geometry file: the shipped default, exact round trips, and clear errors for malformed files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from kinematics import (
    GeometryError,
    default_geometry_path,
    geometry_to_toml,
    inverse_kinematics,
    load_geometry,
    save_geometry,
)
from tests.helpers import DEFAULT_GEOMETRY


def test_default_geometry_is_the_documented_rig() -> None:
    geometry = load_geometry(default_geometry_path())
    assert default_geometry_path() == DEFAULT_GEOMETRY
    assert geometry.name == "default"
    base_radius = np.linalg.norm(geometry.base[:, :2], axis=1)
    platform_radius = np.linalg.norm(geometry.platform[:, :2], axis=1)
    assert np.allclose(base_radius, 1500.0, atol=1.0) and np.allclose(platform_radius, 1000.0, atol=1.0)
    np.testing.assert_allclose(geometry.home, [0, 0, 1800, 0, 0, 0])
    np.testing.assert_allclose(geometry.workspace_max[3:], np.radians(10.0))
    assert len(geometry.balls_platform) >= 4 and len(geometry.balls_base) >= 3


def test_save_and_load_round_trip_exactly(tmp_path: Path) -> None:
    geometry = load_geometry(DEFAULT_GEOMETRY)
    path = tmp_path / "copy.toml"
    save_geometry(geometry, path, comment="a copy\nwith two lines")
    again = load_geometry(path)
    assert again.same_as(geometry) and again.name == geometry.name
    assert path.read_text().startswith("# a copy\n# with two lines\n")
    assert list(tmp_path.iterdir()) == [path]  # no temp file left


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def default_text() -> str:
    return DEFAULT_GEOMETRY.read_text()


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda t: t.replace("offset = 1450.0", "offset = \"long\"", 1), r"leg\[1\]\.offset': expected a number"),
    (lambda t: t.replace("platform = [", "platform = [1.0, ", 1), r"leg\[1\]\.platform': expected a list of 3"),
    (lambda t: t.replace("stroke = [0.0, 1180.0]", "stroke = [1180.0, 0.0]", 1), r"leg\[1\]\.stroke': minimum"),
    (lambda t: t.replace("scale = 0.0", "scale = 5.0", 1), r"not a small relative error"),
    (lambda t: t.replace("offset = 1450.0", "offset = nan", 1), r"not finite"),
    (lambda t: t.replace("[workspace]", "[workspacex]"), r"key 'workspace': missing table"),
    (lambda t: t.replace("home = [0.0, 0.0, 1800.0", "home = [0.0, 0.0, 2800.0"), r"home lies outside"),
    (lambda t: t.replace("max = [200.0, 200.0, 1950.0, 10.0", "max = [200.0, 200.0, 1950.0, 100.0"), r"90 degrees"),
    (lambda t: t.replace("joint = 1.0", "joint = -1.0"), r"tolerance\.joint': must be > 0"),
    (lambda t: t.split("[[leg]]", 1)[0] + "[[leg]]" + t.split("[[leg]]", 2)[2], r"exactly 6 \[\[leg\]\] tables, found 5"),
    (lambda t: t.replace("base = [[1900.0, 0.0, 50.0], [0.0, 1900.0, 30.0], [-1900.0, 0.0, 70.0], [0.0, -1900.0, 40.0]]",
                         "base = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]"), r"collinear"),
    (lambda t: t.replace("name = \"default\"", "name = [1]"), r"key 'name'"),
    (lambda t: t + "\n[broken\n", r"not valid TOML.*line"),
])
def test_malformed_geometry_names_file_key_and_fix(tmp_path: Path, edit, expected: str) -> None:
    path = write(tmp_path, edit(default_text()))
    with pytest.raises(GeometryError, match=expected) as caught:
        load_geometry(path)
    assert str(path) in str(caught.value) and "Fix:" in str(caught.value)


def test_missing_file_is_a_geometry_error(tmp_path: Path) -> None:
    with pytest.raises(GeometryError, match="no such geometry file"):
        load_geometry(tmp_path / "nope.toml")


def test_written_toml_is_in_the_documented_schema() -> None:
    doc = tomllib.loads(geometry_to_toml(load_geometry(DEFAULT_GEOMETRY)))
    assert set(doc) == {"name", "leg", "workspace", "tooling_balls", "tolerance"}
    assert len(doc["leg"]) == 6 and set(doc["leg"][0]) == {"base", "platform", "offset", "scale", "stroke"}
    assert doc["workspace"]["max"][3] == pytest.approx(10.0)


def nth_leg_replaced(text: str, leg: int, old: str, new: str) -> str:
    """`text` with `old` replaced by `new` inside the [[leg]] table number `leg` (1-based)."""
    blocks = text.split("[[leg]]")
    assert old in blocks[leg]
    blocks[leg] = blocks[leg].replace(old, new, 1)
    return "[[leg]]".join(blocks)


def legs_lines(text: str, leg: int, key: str) -> str:
    return next(line for line in text.split("[[leg]]")[leg].splitlines() if line.startswith(f"{key} ="))


@pytest.mark.parametrize(("case", "expected"), [
    ("two identical legs", r"leg\[2\]'.*legs 1 and 2 have the same base and platform joints.*Fix:"),
    ("home outside a stroke", r"workspace.home'.*outside the stroke: leg 3 reads {home_reading} mm, stroke \[0, 100\]"
                              r".*Fix:"),
    ("singular at home", r"singular at home.*Fix:"),
])
def test_a_geometry_that_is_not_a_mechanism_is_refused(tmp_path: Path, case: str, expected: str) -> None:
    text = default_text()
    if case == "two identical legs":
        for key in ("base", "platform"):
            text = nth_leg_replaced(text, 2, legs_lines(text, 2, key), legs_lines(text, 1, key))
    elif case == "home outside a stroke":
        text = nth_leg_replaced(text, 3, "stroke = [0.0, 1180.0]", "stroke = [0.0, 100.0]")
    else:
        for leg in range(1, 7):
            text = nth_leg_replaced(text, leg, legs_lines(text, leg, "platform"), "platform = [0.0, 0.0, 0.0]")
    default = load_geometry(DEFAULT_GEOMETRY)
    home_reading = f"{inverse_kinematics(default, default.home).readings[0, 2]:.1f}".replace(".", r"\.")
    with pytest.raises(GeometryError, match=expected.format(home_reading=home_reading)):
        load_geometry(write(tmp_path, text))
