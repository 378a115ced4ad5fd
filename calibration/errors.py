"""Typed errors of the calibration layer; each message says what went wrong and what to do."""

from __future__ import annotations


class CalibrationError(Exception):
    """Base of every error raised by the calibration package."""


class SampleFormatError(CalibrationError, ValueError):
    """A samples or poses file is malformed; names the file, the line and the column."""

    def __init__(self, path: str, line: int, column: str, problem: str, fix: str) -> None:
        self.path = path
        self.line = line
        self.column = column
        self.problem = problem
        where = f"{path}, line {line}" + (f", column '{column}'" if column else "")
        super().__init__(f"{where}: {problem}. Fix: {fix}")


class IdentifiabilityError(CalibrationError):
    """The chosen parameters cannot be identified from the given samples (rank or sample count)."""


class ConvergenceError(CalibrationError):
    """The identification did not converge to a usable geometry."""
