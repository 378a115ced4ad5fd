"""The shipped data files: the default geometry and the default 120-pose plan (package data, any install)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["DEFAULT_GEOMETRY", "DEFAULT_POSES", "shipped_path"]

DEFAULT_GEOMETRY = "default.toml"
DEFAULT_POSES = "poses-120.csv"


def shipped_path(name: str) -> Path:
    """The path of a shipped data file, e.g. `shipped_path("default.toml")`; works in wheels and editable installs."""
    return Path(str(resources.files(__package__).joinpath(name)))
