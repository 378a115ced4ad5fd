"""The import arrows of DESIGN.md hold: each package imports only the layers below it, and never by string."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.helpers import REPO_ROOT

# package -> the packages of ours it may import (besides itself). configs is data, at the very bottom.
ALLOWED: dict[str, set[str]] = {
    "configs": set(),
    "kinematics": {"configs"},
    "drivers": set(),
    "calibration": {"kinematics", "configs"},
    "sim_backend": {"kinematics", "drivers", "configs"},
    "hil": {"kinematics", "drivers", "calibration", "sim_backend", "configs"},
}
# sim_backend speaks the protocols drivers defines: frame codecs and the network shim, never the driver classes.
SIM_MAY_USE_FROM_DRIVERS = {"drivers.canopen.protocol", "drivers.cmm.serial_protocol", "drivers.can.network", "drivers.canopen.pdo_layout",
                            "drivers.canopen.rig"}
STRING_IMPORTS = {"import_module", "__import__"}


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import statement in a file, at any depth."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def string_imports_of(path: Path) -> list[int]:
    """Lines that call importlib.import_module or __import__."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name in STRING_IMPORTS:
                lines.append(node.lineno)
    return lines


def package_files() -> list[tuple[str, Path]]:
    return [(package, path) for package in ALLOWED for path in sorted((REPO_ROOT / package).rglob("*.py"))]


def arrow_violations() -> list[str]:
    """Every import that runs against the arrows, as 'file:line: a -> b'."""
    bad = []
    for package, path in package_files():
        where = path.relative_to(REPO_ROOT)
        for line, module in imports_of(path):
            top = module.split(".")[0]
            if top not in ALLOWED or top == package:
                continue
            if top not in ALLOWED[package]:
                bad.append(f"{where}:{line}: {package} -> {module}")
            elif package == "sim_backend" and top == "drivers" and not any(
                    module == m or module.startswith(m + ".") for m in SIM_MAY_USE_FROM_DRIVERS):
                bad.append(f"{where}:{line}: sim_backend uses the driver class {module}; share the codecs only")
        bad += [f"{where}:{line}: import by string" for line in string_imports_of(path)]
    return bad


def test_every_import_runs_down_the_layers() -> None:
    assert arrow_violations() == []


def test_the_checker_sees_an_arrow_that_runs_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = tmp_path / "calibration"
    fake.mkdir()
    (fake / "bad.py").write_text("import importlib\n\n\ndef f():\n    from hil.log import format as logformat\n"
                                 "    return importlib.import_module('hil.log.format')\n")
    monkeypatch.setattr("tests.test_import_contract.REPO_ROOT", tmp_path)
    monkeypatch.setattr("tests.test_import_contract.ALLOWED", {"calibration": {"kinematics"}, "hil": set()})
    assert arrow_violations() == ["calibration/bad.py:5: calibration -> hil.log.format",
                                  "calibration/bad.py:6: import by string"]
