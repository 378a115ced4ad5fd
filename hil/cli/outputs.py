"""The one output policy of every subcommand: never replace an input, never replace a result unasked.

Each command names its inputs and outputs up front (`OutputPlan.check`), before any long work, so a refusal
costs nothing. Writes then go through the atomic writers (temp file in the same folder, then a rename).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path


class OutputError(Exception):
    """An output would replace an input or an existing result; the message says what to do."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


@dataclass
class OutputPlan:
    """The files a command reads and the files it will write, checked together."""

    inputs: list[Path] = field(default_factory=list)
    outputs: dict[Path, str] = field(default_factory=dict)  # path -> what it is, for messages

    def read(self, *paths: str | os.PathLike[str] | None) -> OutputPlan:
        """Declare input files (None is skipped)."""
        self.inputs += [Path(p) for p in paths if p is not None]
        return self

    def write(self, path: str | os.PathLike[str] | None, what: str) -> OutputPlan:
        """Declare an output file (None is skipped)."""
        if path is not None:
            self.outputs[Path(path)] = what
        return self

    def check(self, force: bool, resume_hint: str = "") -> None:
        """OutputError unless every output is new (or `force`) and none is an input or another output."""
        seen: list[Path] = []
        for out, what in self.outputs.items():
            for source in self.inputs:
                if _same_file(out, source) or out.resolve() == source.resolve():
                    raise OutputError(f"{out}: the {what} would replace the input {source}. "
                                      "Fix: write it under another name")
            for other in seen:
                if out.resolve() == other.resolve() or _same_file(out, other):
                    raise OutputError(f"{out}: named for two outputs. Fix: give each output its own file")
            seen.append(out)
            if out.is_dir():
                raise OutputError(f"{out}: is a folder, not a file. Fix: name a file for the {what}")
            if out.exists() and not force:
                hint = resume_hint or "give --force to replace it"
                raise OutputError(f"{out}: already exists (the {what}). Fix: choose another name, or {hint}")


def check_output_folder(folder: Path, names: Iterable[str], force: bool) -> None:
    """OutputError when `folder` already holds any of `names` and `force` is not given."""
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: exists and is not a folder. Fix: choose another --out")
    present = sorted(n for n in names if (folder / n).exists())
    if present and not force:
        raise OutputError(f"{folder}: already holds {', '.join(present)} from an earlier run. Fix: choose another "
                          "--out, or give --force to replace them")
