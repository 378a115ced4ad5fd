"""Helpers and constants shared by the test modules (fixtures live in conftest.py, helpers here)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GEOMETRY = REPO_ROOT / "configs" / "default.toml"


def stewart(*args: str, timeout: float = 300.0, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run `python -m hil.cli ARGS` in a subprocess (the same code as the `stewart` script); text output."""
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd or REPO_ROOT)
