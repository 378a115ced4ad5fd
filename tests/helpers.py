"""Helpers and constants shared by the test modules (fixtures live in conftest.py, helpers here)."""

from __future__ import annotations

import contextlib
import functools
import io
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from hil.log import format as fmt

if TYPE_CHECKING:
    from kinematics import Poses

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GEOMETRY = REPO_ROOT / "configs" / "default.toml"


@functools.cache
def campaign_poses() -> Poses:
    """The tests' 12-pose campaign plan (the demo's pose selection, seed 4; mm, rad): computed once, when first
    asked for (the D-optimal selection takes ~0.7 s, which collection paid three times over)."""
    from hil.demo import calibration_poses
    from kinematics import load_geometry

    return calibration_poses(load_geometry(DEFAULT_GEOMETRY), 12, seed=4)


def checkout_pythonpath() -> str:
    """PYTHONPATH for a child process: this checkout first (whichever clone is installed), then the caller's."""
    return os.pathsep.join([str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])


def stewart(*args: str, timeout: float = 300.0, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run `python -m hil.cli ARGS` in a subprocess (the same code as the `stewart` script); text output."""
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd or REPO_ROOT)


def stewart_here(*args: str) -> subprocess.CompletedProcess[str]:
    """`stewart ARGS` in this process (the same parser and error funnel as the script, without a Python start):
    for help and refusals that stop before anything runs. Its exit code and captured output."""
    from hil.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exit_:  # argparse: --help and usage errors
            code = exit_.code if isinstance(exit_.code, int) else 1
    return subprocess.CompletedProcess(["stewart", *args], code, out.getvalue(), err.getvalue())


def samples_logged(log: Path) -> int:
    """The samples in a log that a run is still writing; 0 before its writer has put out the header."""
    try:
        return len(fmt.read_log(log, [fmt.TOPIC_SAMPLES]).topic(fmt.TOPIC_SAMPLES))
    except fmt.LogFormatError:  # absent, or opened and still empty
        return 0


def wait_for(condition: Callable[[], bool], timeout_s: float = 2.0, poll_s: float = 0.002) -> bool:
    """Poll `condition` every `poll_s` until true (True) or `timeout_s` has passed (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True
