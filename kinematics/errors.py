"""Typed errors of the kinematics layer; each message says what went wrong and what to do."""

from __future__ import annotations


class KinematicsError(Exception):
    """Base of every error raised by the kinematics package."""


class GeometryError(KinematicsError, ValueError):
    """A geometry file or geometry value is malformed; the message names the file, the key and the fix."""


class LimitError(KinematicsError):
    """A pose or a reading lies outside the workspace or the stroke."""


class FKError(KinematicsError):
    """Forward kinematics found no trustworthy pose; carries the reason, the iteration count and the condition."""

    def __init__(self, reason: str, iterations: int, condition: float, detail: str = "") -> None:
        self.reason = reason
        self.iterations = iterations
        self.condition = condition
        self.detail = detail
        text = f"forward kinematics failed: {reason} after {iterations} iterations (Jacobian condition {condition:.3g})"
        super().__init__(f"{text}; {detail}" if detail else text)
