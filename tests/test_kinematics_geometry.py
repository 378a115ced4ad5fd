"""The geometry file: the shipped default, exact round trips, and clear errors for malformed files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from kinematics import GeometryError, default_geometry_path, geometry_to_toml, load_geometry, save_geometry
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
