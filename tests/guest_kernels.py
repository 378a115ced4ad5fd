"""The socketcan guest's compiled kernels, made on the host before the boot.

numba keys its cache by CPU, and a kernel compiled under emulation costs each process of the guest ~45 s (a cold
`warm_up` took 64 s there, a cached one 18 s). Generic x86-64 code on both sides shares one cache, which the host
fills in a few seconds (`warm_guest_kernels`) by running `python3 -m tests.guest_kernels` with the guest's numba
settings: the simulator and the controller in one process, through one move.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.helpers import REPO_ROOT, checkout_pythonpath

GUEST_NUMBA_CPU = "generic"


def guest_numba_env(cache: Path) -> dict[str, str]:
    """Where the guest's compiled kernels live (under the guest's cache folder), and the CPU they are for."""
    return {"NUMBA_CACHE_DIR": str(cache / "numba"), "NUMBA_CPU_NAME": GUEST_NUMBA_CPU}


def warm_guest_kernels(cache: Path, timeout_s: float = 300.0) -> None:
    """Compile, on the host and into the guest's cache, the kernels that the guest's simulator and controller use.
    A failure is only said: the guest then compiles them itself, slowly."""
    env = dict(os.environ, PYTHONPATH=checkout_pythonpath(), **guest_numba_env(cache))
    try:
        done = subprocess.run([sys.executable, "-m", "tests.guest_kernels"], env=env, cwd=REPO_ROOT,
                              capture_output=True, text=True, timeout=timeout_s)
        failed = done.returncode != 0 and f"exit {done.returncode}: {done.stderr.strip()[-2000:]}"
    except subprocess.TimeoutExpired:
        failed = f"not done within {timeout_s:.0f} s"
    if failed:
        print(f"socketcan guest: the kernels were not compiled ahead ({failed}); the guest compiles them",
              file=sys.stderr)


def _move_the_simulator_once() -> None:
    """The simulator and the controller in this process on a virtual bus, through one move: every kernel that
    their processes use is compiled once (into NUMBA_CACHE_DIR, for NUMBA_CPU_NAME)."""
    import numpy as np

    from hil.loop.controller import Controller
    from hil.session import Endpoints, open_hardware
    from kinematics import default_geometry_path, forward_kinematics, load_geometry, readings_for_pose
    from sim_backend import SimConfig, Simulator

    geometry = load_geometry(default_geometry_path())
    readings, _ = readings_for_pose(geometry, geometry.home)
    for writable in ((True, True), (True, False), (False, True), (False, False)):  # FK of logged, read-only arrays
        arrays = np.array(readings), np.array(geometry.home)
        for array, flag in zip(arrays, writable, strict=True):
            array.setflags(write=flag)
        forward_kinematics(geometry, *arrays)
    with Simulator(SimConfig(transport="virtual", channel="warm-kernels")) as sim, \
            open_hardware(Endpoints.from_json(sim.endpoints())) as (_bus, legs, _cmm), \
            Controller(legs, geometry) as controller:
        controller.enable()
        controller.move_to(geometry.home + np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.01]))
        controller.wait_settled(10.0)


if __name__ == "__main__":
    _move_the_simulator_once()
