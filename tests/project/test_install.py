"""A user's install works: the built wheel, installed into a fresh virtual environment, runs from any folder
with the shipped data (default geometry, poses, EDS files); and the python-can internals we override exist."""

from __future__ import annotations

import inspect
import os
import site
import subprocess
import sys
import venv
from pathlib import Path

import can
import pytest
from can.interfaces.slcan import slcanBus

from drivers.can.slcan import FastSlcanBus
from tests.helpers import REPO_ROOT


def run(command: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv (dependencies from this interpreter's site-packages) with the wheel installed; its bin/."""
    root = tmp_path_factory.mktemp("install")
    built = run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(root / "dist"), str(REPO_ROOT)],
                root)
    assert built.returncode == 0, built.stdout + built.stderr
    wheel = next((root / "dist").glob("stewart_hil-*.whl"))
    venv.EnvBuilder(with_pip=False).create(root / "venv")
    python = root / "venv" / "bin" / "python"
    # The venv sees the packages of the interpreter that runs the tests (numpy, scipy, ...: a virtual
    # environment's, not its base interpreter's) through a .pth file, and gets its own copy of ours. Lines of a
    # .pth are plain path entries: the editable install's finder in those folders is not loaded.
    seen = run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], root)
    assert seen.returncode == 0, seen.stderr
    folders = dict.fromkeys([*site.getsitepackages(), site.getusersitepackages()])
    (Path(seen.stdout.strip()) / "tests-dependencies.pth").write_text("".join(f"{f}\n" for f in folders))
    installed_ = run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
                      "--ignore-installed", "-q", str(wheel)], root)
    assert installed_.returncode == 0, installed_.stdout + installed_.stderr
    return root / "venv" / "bin"


def test_the_wheel_runs_ik_poses_and_calibrate_from_any_folder(installed: Path, tmp_path: Path) -> None:
    where = run([str(installed / "python"), "-c", "import configs, drivers, hil; print(hil.__file__); "
                 "print(configs.shipped_path('default.toml'))"], tmp_path)
    assert where.returncode == 0, where.stderr
    module, geometry = where.stdout.split()
    assert Path(module).is_relative_to(installed.parent) and Path(geometry).is_file(), where.stdout
    stewart = str(installed / "stewart")
    ik = run([stewart, "ik", "--pose", "-12.5,3,1900,0,0,0"], tmp_path)
    assert ik.returncode == 0 and ik.stdout.count(" mm") == 6, ik.stderr
    poses = run([stewart, "poses", "--method", "random", "-n", "40", "-o", "poses.csv"], tmp_path)
    assert poses.returncode == 0 and (tmp_path / "poses.csv").is_file(), poses.stderr
    simulate = run([str(installed / "python"), "-c",
                    "import numpy as np\n"
                    "from calibration.samples import read_poses_csv, write_samples_csv\n"
                    "from calibration.simulate import perturbed_geometry, simulate_samples\n"
                    "from kinematics import default_geometry_path, load_geometry\n"
                    "g = load_geometry(default_geometry_path()); rng = np.random.default_rng(1)\n"
                    "poses, _ = read_poses_csv('poses.csv')\n"
                    "write_samples_csv('samples.csv', simulate_samples(perturbed_geometry(g, 0.3, rng), poses, "
                    "0.005, rng))\n"], tmp_path)
    assert simulate.returncode == 0, simulate.stderr
    calibrate = run([stewart, "calibrate", "samples.csv", "--folds", "0", "-o", "cal.toml"], tmp_path)
    assert calibrate.returncode == 0, calibrate.stderr
    assert "wrote cal.toml" in calibrate.stdout and (tmp_path / "cal.toml").is_file()
    eds = run([str(installed / "python"), "-c", "from drivers.canopen import protocol as cp; "
               "print(*[cp.eds_path(d).is_file() for d in ('encoder', 'drive')])"], tmp_path)
    assert eds.returncode == 0 and eds.stdout.split() == ["True", "True"], eds.stdout + eds.stderr


def test_the_python_can_internals_fast_slcan_overrides_are_still_there() -> None:
    """FastSlcanBus overrides `_read`/`_write` and uses `_buffer`, `serialPortOrig`, `LINE_TERMINATOR`:
    a python-can release that renames them must fail here, loudly, not on a rig."""
    for name, parameters in (("_read", ["self", "timeout"]), ("_write", ["self", "string"])):
        assert list(inspect.signature(getattr(slcanBus, name)).parameters) == parameters, name
        assert getattr(FastSlcanBus, name) is not getattr(slcanBus, name)
    assert slcanBus.LINE_TERMINATOR == b"\r"
    bus = FastSlcanBus("loop://", bitrate=500_000, sleep_after_open=0)
    try:
        assert isinstance(bus._buffer, bytearray) and bus.serialPortOrig is not None
        while bus._read(0.05) is not None:  # loop:// echoes the set-up commands (close, bit rate, open)
            pass
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        echoed = bus._read(0.5)  # loop:// echoes the command line: python-can's own encoding, our reader
        assert echoed == "t1232" + "0102\r"
    finally:
        bus.shutdown()
