"""The rig in Foxglove's 3D panel: one `foxglove.SceneUpdate` (JSON, metres, frame "base") per snapshot.

Drawn from the geometry in use (a calibrated geometry draws the calibrated rig):
- the base and platform plates (joint circles as line loops, joints as spheres);
- six legs from base joint to platform joint, coloured by drive state (active, hold, fault, at a stroke limit);
- the tooling balls of the last CMM sample: measured, and predicted by the geometry from that sample's leg
  readings (FK), side by side; their gap is the geometry's error at that pose;
- the commanded pose as a translucent ghost platform.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil import logformat as fmt
from kinematics import FKError, Geometry, forward_kinematics, readings_from_poses, rotation_matrices

Points = NDArray[np.float64]  # (M, 3) mm

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "active": (0.20, 0.75, 0.30, 1.0), "hold": (0.95, 0.65, 0.10, 1.0), "fault": (0.90, 0.15, 0.15, 1.0),
    "limit": (0.85, 0.20, 0.85, 1.0), "unknown": (0.55, 0.55, 0.55, 1.0),
    "base": (0.35, 0.40, 0.50, 1.0), "platform": (0.25, 0.55, 0.85, 1.0), "ghost": (0.60, 0.80, 1.00, 0.35),
    "measured": (0.10, 0.35, 0.95, 1.0), "predicted": (1.00, 0.55, 0.00, 0.6),
}
LIMIT_FRACTION = 0.01  # a reading within 1 % of the stroke from either end is "at limit"
JOINT_MM, BALL_MM, LINE_MM = 40.0, 25.0, 15.0


@dataclass(frozen=True)
class RigSnapshot:
    """What the scene shows at one instant (mm, rad): poses, the six drive states and the last CMM balls."""

    time_ns: int
    measured: NDArray[np.float64] | None  # FK pose, or None before the first reading
    commanded: NDArray[np.float64] | None
    drive_states: Sequence[str | None]  # per leg: a DriveState name ("ENABLED", "HOLD", "FAULT", ...) or None
    balls_measured: Points | None = None  # last CMM sample's balls, base frame, mm
    sample_readings: NDArray[np.float64] | None = None  # the leg readings of that sample, mm


def leg_states(geometry: Geometry, pose: NDArray[np.float64] | None, drive_states: Sequence[str | None]) -> list[str]:
    """Per leg: fault, limit (a reading at a stroke end), hold, active or unknown."""
    readings = readings_from_poses(geometry, pose[None, :])[0] if pose is not None else None
    span = geometry.stroke[:, 1] - geometry.stroke[:, 0]
    out = []
    for leg, state in enumerate(drive_states):
        name = (state or "").upper()
        near_end = readings is not None and bool(
            min(readings[leg] - geometry.stroke[leg, 0], geometry.stroke[leg, 1] - readings[leg])
            <= LIMIT_FRACTION * span[leg])
        out.append("fault" if "FAULT" in name else "limit" if near_end else "hold" if "HOLD" in name
                   else "active" if name else "unknown")
    return out


def platform_points(points: Points, pose: NDArray[np.float64]) -> Points:
    """Platform-frame points (M, 3) mm in the base frame at `pose` (mm, rad)."""
    rotation = rotation_matrices(pose[3:])[0]
    out: Points = points @ rotation.T + pose[:3]
    return out


def _point(p: NDArray[np.float64]) -> dict[str, float]:
    return {"x": float(p[0]) / 1000.0, "y": float(p[1]) / 1000.0, "z": float(p[2]) / 1000.0}


def _colour(name: str) -> dict[str, float]:
    r, g, b, a = COLOURS[name]
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _line(points: Points, kind: int, colour: str, colours: Sequence[str] = ()) -> dict[str, Any]:
    return {"type": kind, "pose": _IDENTITY, "thickness": LINE_MM / 1000.0, "scale_invariant": False,
            "points": [_point(p) for p in points], "color": _colour(colour),
            "colors": [_colour(c) for c in colours], "indices": []}


def _spheres(points: Points, size_mm: float, colour: str) -> list[dict[str, Any]]:
    size = {"x": size_mm / 1000.0, "y": size_mm / 1000.0, "z": size_mm / 1000.0}
    return [{"pose": {"position": _point(p), "orientation": _IDENTITY["orientation"]}, "size": size,
             "color": _colour(colour)} for p in points]


def _entity(entity_id: str, time_ns: int, lines: Sequence[dict[str, Any]] = (),
            spheres: Sequence[dict[str, Any]] = (), texts: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    return {"timestamp": fmt.stamp(time_ns), "frame_id": fmt.BASE_FRAME, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [], "arrows": [], "cubes": [],
            "spheres": list(spheres), "cylinders": [], "lines": list(lines), "triangles": [], "texts": list(texts),
            "models": []}


def scene_update(geometry: Geometry, snapshot: RigSnapshot) -> dict[str, Any]:
    """The foxglove.SceneUpdate of one snapshot, built from `geometry` (metres, base frame)."""
    t = snapshot.time_ns
    loop, segments = 1, 2  # LINE_LOOP, LINE_LIST
    entities = [_entity("base", t, [_line(geometry.base, loop, "base")], _spheres(geometry.base, JOINT_MM, "base"))]
    if snapshot.measured is not None:
        joints = platform_points(geometry.platform, snapshot.measured)
        states = leg_states(geometry, snapshot.measured, snapshot.drive_states)
        ends = np.empty((12, 3))
        ends[0::2], ends[1::2] = geometry.base, joints
        entities.append(_entity("platform", t, [_line(joints, loop, "platform")],
                                _spheres(joints, JOINT_MM, "platform")))
        labels = [{"pose": {"position": _point((b + j) / 2.0), "orientation": _IDENTITY["orientation"]},
                   "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _colour(s),
                   "text": f"leg {k + 1}: {s}"} for k, (b, j, s) in enumerate(zip(geometry.base, joints, states,
                                                                                    strict=True))]
        entities.append(_entity("legs", t, [_line(ends, segments, "unknown", [s for s in states for _ in (0, 1)])],
                                texts=labels))
    if snapshot.balls_measured is not None and len(snapshot.balls_measured):
        entities.append(_entity("balls/measured", t, spheres=_spheres(snapshot.balls_measured, BALL_MM, "measured")))
        if snapshot.sample_readings is not None:
            try:
                pose = forward_kinematics(geometry, snapshot.sample_readings, snapshot.measured)
            except FKError:
                pose = None
            if pose is not None:
                predicted = platform_points(geometry.balls_platform, pose)
                entities.append(_entity("balls/predicted", t, spheres=_spheres(predicted, BALL_MM, "predicted")))
    if snapshot.commanded is not None:
        ghost = platform_points(geometry.platform, snapshot.commanded)
        ends = np.empty((12, 3))
        ends[0::2], ends[1::2] = geometry.base, ghost
        entities.append(_entity("commanded", t, [_line(ghost, loop, "ghost"), _line(ends, segments, "ghost")]))
    return {"deletions": [], "entities": entities}
