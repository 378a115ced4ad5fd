"""The import arrows of DESIGN.md hold: each package imports only the layers below it, and never by string."""

from __future__ import annotations

import ast
import functools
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
SIM_MAY_USE_FROM_DRIVERS = {"drivers.canopen.protocol", "drivers.canopen.pdo_layout", "drivers.canopen.rig",
                            "drivers.canopen.cia408", "drivers.canopen.drive_layout",
                            "drivers.can.network", "drivers.can.bit_time", "drivers.cmm.serial_protocol", "drivers.cmm.ipp_protocol",
                            "drivers.errors"}
# Modules that other rooms import by name, besides a room's package: the codecs above, the log format, the errors.
PUBLIC_MODULES = SIM_MAY_USE_FROM_DRIVERS | {"hil.log.format", "calibration.errors", "kinematics.errors"}
# Root packages whose own modules are imported one by one: their __init__ imports none of their rooms.
BY_MODULE = {"drivers", "hil"}
# room -> rooms it must not import (DESIGN.md: the hot path knows no view or CLI; a CMM knows no CANopen).
FORBIDDEN: dict[str, set[str]] = {
    "hil.loop": {"hil.view", "hil.cli"},
    "hil.log": {"hil.loop", "hil.view", "hil.cli"},
    "hil.view": {"hil.cli"},
    "drivers.can": {"drivers.canopen", "drivers.cmm"},
    "drivers.cmm": {"drivers.canopen", "drivers.can"},
}
MAX_MODULE_LINES = 400
MAX_MODULES_PER_FOLDER = 15
STRING_IMPORTS = {"import_module", "__import__"}


@functools.cache
def _tree_of_text(text: str, filename: str) -> ast.Module:
    return ast.parse(text, filename=filename)


def parsed(path: Path) -> ast.Module:
    """The syntax tree of a file, parsed once per content (the checks walk every module many times)."""
    return _tree_of_text(path.read_text(encoding="utf-8"), str(path))


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import statement in a file, at any depth."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(parsed(path)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def string_imports_of(path: Path) -> list[int]:
    """Lines that call importlib.import_module or __import__."""
    lines = []
    for node in ast.walk(parsed(path)):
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


def module_name(path: Path) -> str:
    """The dotted module of a file under REPO_ROOT (a package's __init__ is the package)."""
    parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(path): path for _, path in package_files()}


def room_of(module: str, modules: dict[str, Path]) -> str:
    """The package a module sits in (a package is its own room)."""
    return module if modules[module].name == "__init__.py" else module.rpartition(".")[0] or module


def exports_of(path: Path) -> set[str]:
    """The names in a module's literal `__all__` (a package lists its public names there)."""
    for node in parsed(path).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
            return {str(element.value) for element in getattr(node.value, "elts", ())
                    if isinstance(element, ast.Constant)}
    return set()


def import_edges(path: Path, modules: dict[str, Path]) -> list[tuple[int, str, list[str]]]:
    """(line, target module, names imported from it) of every import of ours in a file, at any depth."""
    edges: list[tuple[int, str, list[str]]] = []
    for node in ast.walk(parsed(path)):
        if isinstance(node, ast.Import):
            edges += [(node.lineno, alias.name, []) for alias in node.names if alias.name in modules]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in modules:
            exported = exports_of(modules[node.module])
            submodule = {alias.name for alias in node.names
                         if f"{node.module}.{alias.name}" in modules and alias.name not in exported}
            names = [alias.name for alias in node.names if alias.name not in submodule]
            edges += [(node.lineno, f"{node.module}.{name}", []) for name in sorted(submodule)]
            if names:
                edges.append((node.lineno, node.module, names))
    return edges


def room_violations() -> list[str]:
    """Imports into another room that bypass its public names, and imports a room must not make."""
    modules, bad = project_modules(), []
    for source, path in modules.items():
        room, where = room_of(source, modules), path.relative_to(REPO_ROOT)
        for line, target, names in import_edges(path, modules):
            target_room = room_of(target, modules)
            if target_room == room:
                continue
            forbidden = FORBIDDEN.get(room, set())
            if any(target_room == f or target_room.startswith(f + ".") for f in forbidden):
                bad.append(f"{where}:{line}: {room} must not import {target}")
            public = target == target_room or target in PUBLIC_MODULES or target_room in BY_MODULE
            if not public:
                bad.append(f"{where}:{line}: {target} is inside {target_room}; import its public names from "
                           f"{target_room}")
            elif names and target == target_room and target_room not in BY_MODULE:
                exported = exports_of(modules[target_room])
                bad += [f"{where}:{line}: {target_room} does not list {name} in its __all__" for name in names
                        if name not in exported]
    return bad


def import_cycles() -> list[list[str]]:
    """Every set of modules that import each other round a circle (Tarjan's strongly connected components)."""
    modules = project_modules()
    graph = {m: sorted({target for _, target, _ in import_edges(path, modules)} - {m}) for m, path in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for child in graph[node]:
            if child not in index:
                visit(child)
                low[node] = min(low[node], low[child])
            elif child in stack:
                low[node] = min(low[node], index[child])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return cycles


def test_other_rooms_import_only_a_rooms_public_names_and_the_hot_path_knows_no_view() -> None:
    assert room_violations() == []


def test_no_modules_import_each_other_round_a_circle() -> None:
    assert import_cycles() == []


def test_rooms_stay_small_enough_to_read() -> None:
    """No module over MAX_MODULE_LINES lines, no folder with more than MAX_MODULES_PER_FOLDER modules."""
    folders = [*(REPO_ROOT / package for package in ALLOWED), REPO_ROOT / "tests", REPO_ROOT / "benchmarks"]
    files = sorted({path for folder in folders for path in folder.rglob("*.py")})
    long = [f"{path.relative_to(REPO_ROOT)}: {n} lines" for path in files
            if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES]
    per_folder: dict[Path, int] = {}
    for path in files:
        if path.name != "__init__.py":
            per_folder[path.parent] = per_folder.get(path.parent, 0) + 1
    crowded = {str(folder.relative_to(REPO_ROOT)): n for folder, n in per_folder.items() if n > MAX_MODULES_PER_FOLDER}
    assert (long, crowded) == ([], {})


def test_the_checker_sees_an_arrow_that_runs_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = tmp_path / "calibration"
    fake.mkdir()
    (fake / "bad.py").write_text("import importlib\n\n\ndef f():\n    from hil.log import format as logformat\n"
                                 "    return importlib.import_module('hil.log.format')\n")
    monkeypatch.setattr("tests.project.test_import_contract.REPO_ROOT", tmp_path)
    monkeypatch.setattr("tests.project.test_import_contract.ALLOWED", {"calibration": {"kinematics"}, "hil": set()})
    assert arrow_violations() == ["calibration/bad.py:5: calibration -> hil.log.format",
                                  "calibration/bad.py:6: import by string"]


def test_the_room_checks_see_a_bypass_a_forbidden_room_and_a_circle(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    files = {"hil/__init__.py": "", "hil/loop/__init__.py": "__all__: list[str] = []\n",
             "hil/loop/cycle.py": "from hil.view.scene import draw\nfrom hil.view import Missing\n",
             "hil/view/__init__.py": 'from hil.view.scene import draw\n\n__all__ = ["draw"]\n',
             "hil/view/scene.py": "import hil.loop.cycle\n\n\ndef draw():\n    pass\n"}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr("tests.project.test_import_contract.REPO_ROOT", tmp_path)
    monkeypatch.setattr("tests.project.test_import_contract.ALLOWED", {"hil": set()})
    assert room_violations() == [
        "hil/loop/cycle.py:1: hil.loop must not import hil.view.scene",
        "hil/loop/cycle.py:1: hil.view.scene is inside hil.view; import its public names from hil.view",
        "hil/loop/cycle.py:2: hil.loop must not import hil.view",
        "hil/loop/cycle.py:2: hil.view does not list Missing in its __all__",
        "hil/view/scene.py:1: hil.loop.cycle is inside hil.loop; import its public names from hil.loop",
    ]
    assert import_cycles() == [["hil.loop.cycle", "hil.view", "hil.view.scene"]]
