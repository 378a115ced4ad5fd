"""The geometry file (TOML): six legs, workspace, tooling balls and tolerances; see docs/geometry.md.

Files hold mm and degrees; a loaded `Geometry` holds mm and rad. Writes are atomic (temp file, then rename).
A geometry read from a file is checked as a mechanism too (`kinematics.mechanism`).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.covariance import covariance_from_table, covariance_lines
from kinematics.errors import GeometryError
from kinematics.geometry import LEG_COUNT, FloatArray, Geometry, Tolerance
from kinematics.mechanism import check_mechanism

_LABEL = re.compile(r"^(?P<table>[a-z_]+)(?:\[(?P<index>\d+)\])?(?:\.(?P<key>[a-z_]+))?(?: row (?P<row>\d+))?")


def key_line(text: str, label: str) -> int | None:
    """The 1-based line of a key label such as 'leg[3].offset' or 'workspace.min' in TOML text (None if unknown).

    A key that is missing gives the line of its table's header; a table that is missing gives None.
    """
    match = _LABEL.match(label)
    if match is None:
        return None
    table, index, key = match["table"], int(match["index"] or 1), match["key"]
    lines = text.splitlines()
    if match["row"] is not None:  # a matrix row: its own line when the rows are written one per line
        matrix_line = key_line(text, label[:match.start("row")].removesuffix(" row "))
        row = int(match["row"])
        if matrix_line is not None and matrix_line + row <= len(lines) and all(
                lines[matrix_line + k - 1].lstrip().startswith("[") for k in range(1, row + 1)):
            return matrix_line + row
        return matrix_line
    if key is None and table not in ("leg", "workspace", "tooling_balls", "tolerance", "covariance"):
        key, table = table, ""  # a top-level key such as 'name'
    start, seen = 0, 0
    if table:
        header = re.compile(rf"^\s*\[\[?\s*{table}\s*\]\]?\s*(#.*)?$")
        for number, line in enumerate(lines):
            if header.match(line):
                seen += 1
                if seen == index:
                    start = number
                    break
        else:
            return None
        if key is None:
            return start + 1
    assignment = re.compile(rf"^\s*{key}\s*=")
    for number in range(start + 1 if table else 0, len(lines)):
        if table and lines[number].lstrip().startswith("["):
            break
        if not table and lines[number].lstrip().startswith("["):
            return None
        if assignment.match(lines[number]):
            return number + 1
    return start + 1 if table else None


class _Reader:
    """Checks one parsed TOML document key by key, naming the file, the key and its line in every error."""

    def __init__(self, source: str, text: str | None = None) -> None:
        self.source = source
        self.text = text

    def fail(self, key: str, problem: str, fix: str) -> GeometryError:
        line = key_line(self.text, key) if self.text is not None else None
        where = f"{self.source}, line {line}" if line is not None else self.source
        return GeometryError(f"{where}: key '{key}': {problem}. Fix: {fix}")

    def table(self, doc: dict[str, Any], key: str) -> dict[str, Any]:
        value = doc.get(key)
        if not isinstance(value, dict):
            raise self.fail(key, "missing table" if value is None else "must be a table",
                            f"add a [{key}] table as docs/geometry.md shows")
        return value

    def number(self, doc: dict[str, Any], key: str, label: str, positive: bool = False) -> float:
        if key not in doc:
            raise self.fail(label, "missing", "add it (see docs/geometry.md)")
        value = doc[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(label, f"expected a number, got {value!r}", "write a plain number in mm or degrees")
        if not math.isfinite(value):
            raise self.fail(label, f"{value} is not finite", "write a finite number")
        if positive and value <= 0:
            raise self.fail(label, f"must be > 0, got {value}", "write a positive tolerance")
        return float(value)

    def vector(self, doc: dict[str, Any], key: str, label: str, length: int) -> FloatArray:
        if key not in doc:
            raise self.fail(label, "missing", f"add {key} = [{', '.join(['0.0'] * length)}]-style list of {length} numbers")
        value = doc[key]
        if not isinstance(value, list) or len(value) != length:
            got = f"{len(value)} values" if isinstance(value, list) else repr(value)
            raise self.fail(label, f"expected a list of {length} numbers, got {got}", f"give exactly {length} numbers")
        for index, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, int | float) or not math.isfinite(item):
                raise self.fail(label, f"item {index + 1} is {item!r}, not a finite number", "write plain numbers")
        return np.array(value, dtype=np.float64)

    def points(self, doc: dict[str, Any], key: str, label: str, minimum: int) -> FloatArray:
        value = doc.get(key)
        if not isinstance(value, list) or len(value) < minimum:
            raise self.fail(label, f"needs at least {minimum} points [x, y, z]",
                            f"list {minimum} or more tooling-ball centres in mm")
        rows = [self.vector({"p": row}, "p", f"{label}[{i + 1}]", 3) for i, row in enumerate(value)]
        points = np.array(rows)
        centred = points - points.mean(axis=0)
        if np.linalg.matrix_rank(centred, tol=1e-6 * max(1.0, float(np.abs(centred).max()))) < 2:
            raise self.fail(label, "the points are collinear, so they cannot fix a frame",
                            "use at least three balls that are not on one line")
        return points


def geometry_from_dict(doc: dict[str, Any], source: str = "<geometry>", text: str | None = None) -> Geometry:
    """Validate a parsed geometry document (mm, degrees) and return the Geometry (mm, rad); with the TOML
    `text`, errors also name the line."""
    reader = _Reader(source, text)
    name = doc.get("name", "unnamed")
    if not isinstance(name, str):
        raise reader.fail("name", f"expected a string, got {name!r}", 'write name = "my-rig"')
    legs = doc.get("leg")
    if not isinstance(legs, list) or len(legs) != LEG_COUNT or not all(isinstance(leg, dict) for leg in legs):
        count = len(legs) if isinstance(legs, list) else 0
        raise reader.fail("leg", f"expected exactly {LEG_COUNT} [[leg]] tables, found {count}",
                          "give one [[leg]] table per leg, legs 1..6 in order")
    base, platform, offset, scale, stroke = [], [], [], [], []
    for index, leg in enumerate(legs, start=1):
        label = f"leg[{index}]"
        base.append(reader.vector(leg, "base", f"{label}.base", 3))
        platform.append(reader.vector(leg, "platform", f"{label}.platform", 3))
        offset.append(reader.number(leg, "offset", f"{label}.offset"))
        scale.append(reader.number(leg, "scale", f"{label}.scale") if "scale" in leg else 0.0)
        limits = reader.vector(leg, "stroke", f"{label}.stroke", 2)
        if not limits[0] < limits[1]:
            raise reader.fail(f"{label}.stroke", f"minimum {limits[0]} is not below maximum {limits[1]}",
                              "write stroke = [min, max] in mm with min < max")
        stroke.append(limits)
        if abs(scale[-1]) >= 0.5:
            raise reader.fail(f"{label}.scale", f"{scale[-1]} is not a small relative error",
                              "scale is dimensionless (0.001 = 0.1 %), not a percentage")
    workspace = reader.table(doc, "workspace")
    lo = reader.vector(workspace, "min", "workspace.min", 6)
    hi = reader.vector(workspace, "max", "workspace.max", 6)
    home = reader.vector(workspace, "home", "workspace.home", 6)
    if np.any(lo >= hi):
        axis = int(np.argmax(lo >= hi))
        raise reader.fail("workspace", f"min is not below max on axis {axis + 1}", "make every min < max")
    if np.any(home < lo) or np.any(home > hi):
        raise reader.fail("workspace.home", "home lies outside [min, max]", "put home inside the workspace box")
    if np.any(np.abs(np.concatenate([lo[3:], hi[3:]])) >= 90.0):
        raise reader.fail("workspace", "an angle limit is 90 degrees or more",
                          "angles are in degrees and must stay within (-90, 90)")
    balls = reader.table(doc, "tooling_balls")
    tolerance_doc = doc.get("tolerance", {})
    if not isinstance(tolerance_doc, dict):
        raise reader.fail("tolerance", "must be a table", "write a [tolerance] table")
    defaults = Tolerance()
    tolerance = Tolerance(
        joint=reader.number(tolerance_doc, "joint", "tolerance.joint", True) if "joint" in tolerance_doc else defaults.joint,
        offset=reader.number(tolerance_doc, "offset", "tolerance.offset", True) if "offset" in tolerance_doc else defaults.offset,
        scale=reader.number(tolerance_doc, "scale", "tolerance.scale", True) if "scale" in tolerance_doc else defaults.scale,
    )
    to_rad = np.array([1.0, 1.0, 1.0, math.pi / 180, math.pi / 180, math.pi / 180])
    geometry = Geometry(
        name=name,
        base=np.array(base), platform=np.array(platform), offset=np.array(offset), scale=np.array(scale),
        stroke=np.array(stroke),
        workspace_min=lo * to_rad, workspace_max=hi * to_rad, home=home * to_rad,
        balls_platform=reader.points(balls, "platform", "tooling_balls.platform", 3),
        balls_base=reader.points(balls, "base", "tooling_balls.base", 3),
        tolerance=tolerance,
    )
    if "covariance" in doc:
        covariance = covariance_from_table(doc["covariance"], reader.fail)
        geometry = replace(geometry, covariance=covariance)
    # here, not at the top: the check uses IK and the leg Jacobian, which import this module
    check_mechanism(geometry, reader.fail)
    return geometry


def load_geometry(path: str | os.PathLike[str]) -> Geometry:
    """Read and validate a geometry TOML file (mm, degrees); errors name the file, key and fix."""
    source = os.fspath(path)
    try:
        with open(source, "rb") as handle:
            raw = handle.read()
        text = raw.decode("utf-8")
        doc = tomllib.loads(text)
    except FileNotFoundError:
        raise GeometryError(f"{source}: no such geometry file. Fix: give an existing file to --geometry") from None
    except UnicodeDecodeError as error:
        raise GeometryError(f"{source}: not UTF-8 text ({error}). Fix: save the geometry as UTF-8 TOML") from None
    except tomllib.TOMLDecodeError as error:
        raise GeometryError(f"{source}: not valid TOML: {error}. Fix: correct the syntax at that line") from None
    return geometry_from_dict(doc, source, text)


def _number(value: float) -> str:
    text = repr(float(value))
    return "0.0" if text == "-0.0" else text


def _list(values: FloatArray) -> str:
    return "[" + ", ".join(_number(v) for v in values) + "]"


def geometry_to_toml(geometry: Geometry, comment: str = "") -> str:
    """The geometry as TOML text in the documented schema (mm, degrees), exact to the last bit."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append(f'name = "{geometry.name}"')
    for i in range(LEG_COUNT):
        lines += [
            "",
            "[[leg]]",
            f"base = {_list(geometry.base[i])}",
            f"platform = {_list(geometry.platform[i])}",
            f"offset = {_number(geometry.offset[i])}",
            f"scale = {_number(geometry.scale[i])}",
            f"stroke = {_list(geometry.stroke[i])}",
        ]
    to_deg = np.array([1.0, 1.0, 1.0, 180 / math.pi, 180 / math.pi, 180 / math.pi])
    lines += [
        "",
        "[workspace]",
        f"min = {_list(geometry.workspace_min * to_deg)}",
        f"max = {_list(geometry.workspace_max * to_deg)}",
        f"home = {_list(geometry.home * to_deg)}",
        "",
        "[tooling_balls]",
        "platform = [" + ", ".join(_list(p) for p in geometry.balls_platform) + "]",
        "base = [" + ", ".join(_list(p) for p in geometry.balls_base) + "]",
        "",
        "[tolerance]",
        f"joint = {_number(geometry.tolerance.joint)}",
        f"offset = {_number(geometry.tolerance.offset)}",
        f"scale = {_number(geometry.tolerance.scale)}",
        "",
    ]
    if geometry.covariance is not None:
        lines[-1:] = covariance_lines(geometry.covariance, _number)
    return "\n".join(lines)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write text to `path` through a temp file in the same folder and a rename: never a half-written file."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, target)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def save_geometry(geometry: Geometry, path: str | os.PathLike[str], comment: str = "") -> None:
    """Write the geometry to a TOML file atomically."""
    atomic_write_text(path, geometry_to_toml(geometry, comment))
