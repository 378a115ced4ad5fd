"""The rig in Foxglove's 3D panel: one `foxglove.SceneUpdate` (JSON, metres, frame "base") per snapshot.

Drawn from the geometry in use (a calibrated geometry draws the calibrated rig):
- the base and platform plates (joint circles as line loops, joints as spheres);
- six legs from base joint to platform joint, coloured by CiA 408 drive state (ACTIVE, HOLD, a FAULT_* state, INIT or DISABLED, at a stroke limit);
- the tooling balls of the last CMM sample: measured, and predicted by the geometry from that sample's leg
  readings (FK), side by side; their gap is the geometry's error at that pose;
- the commanded pose as a translucent ghost platform (in `stewart follow`, the streamed pose);
- when the geometry carries a covariance (a calibrated geometry), the predicted 1σ pose error at the current
  pose as a label on the platform (`calibration.accuracy`), or "outside" where it would be extrapolated.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.accuracy import INSIDE, predict_accuracy
from hil.log import format as fmt
from kinematics import FKError, Geometry, forward_kinematics, readings_from_poses, rotation_matrices

Points = NDArray[np.float64]  # (M, 3) mm

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "active": (0.20, 0.75, 0.30, 1.0), "hold": (0.95, 0.65, 0.10, 1.0), "fault": (0.90, 0.15, 0.15, 1.0),
    "limit": (0.85, 0.20, 0.85, 1.0), "unknown": (0.55, 0.55, 0.55, 1.0), "off": (0.30, 0.30, 0.30, 1.0),
    "base": (0.35, 0.40, 0.50, 1.0), "platform": (0.25, 0.55, 0.85, 1.0), "ghost": (0.60, 0.80, 1.00, 0.35),
    "measured": (0.10, 0.35, 0.95, 1.0), "predicted": (1.00, 0.55, 0.00, 0.6), "probe": (0.95, 0.95, 0.20, 1.0),
    "accuracy": (1.00, 1.00, 1.00, 1.0),
}
LIMIT_FRACTION = 0.01  # a reading within 1 % of the stroke from either end is "at limit"
JOINT_MM, BALL_MM, LINE_MM, PROBE_MM = 40.0, 25.0, 15.0, 8.0


@dataclass(frozen=True)
class RigSnapshot:
    """What the scene shows at one instant (mm, rad): poses, the six drive states and the last CMM balls."""

    time_ns: int
    measured: NDArray[np.float64] | None  # FK pose, or None before the first reading
    commanded: NDArray[np.float64] | None
    drive_states: Sequence[str | None]  # per leg: a CiA 408 state name ("ACTIVE", "HOLD", "FAULT_HOLD", ...) or None
    balls_measured: Points | None = None  # last CMM sample's balls, base frame, mm
    sample_readings: NDArray[np.float64] | None = None  # the leg readings of that sample, mm
    probe_points: Points | None = None  # a probing CMM's last reported points (tip centres), base frame, mm


def leg_states(geometry: Geometry, pose: NDArray[np.float64] | None, drive_states: Sequence[str | None]) -> list[str]:
    """Per leg: fault (a FAULT_* state), limit (a reading at a stroke end), hold (HOLD), active (ACTIVE),
    off (NOT_READY, INIT, DISABLED: valves fail-safe) or unknown (no status yet)."""
    readings = readings_from_poses(geometry, pose[None, :])[0] if pose is not None else None
    span = geometry.stroke[:, 1] - geometry.stroke[:, 0]
    out = []
    for leg, state in enumerate(drive_states):
        name = (state or "").upper()
        near_end = readings is not None and bool(
            min(readings[leg] - geometry.stroke[leg, 0], geometry.stroke[leg, 1] - readings[leg])
            <= LIMIT_FRACTION * span[leg])
        out.append("fault" if name.startswith("FAULT") else "limit" if near_end else "hold" if name == "HOLD"
                   else "active" if name == "ACTIVE" else "off" if name else "unknown")
    return out


def platform_points(points: Points, pose: NDArray[np.float64]) -> Points:
    """Platform-frame points (M, 3) mm in the base frame at `pose` (mm, rad)."""
    rotation = rotation_matrices(pose[3:])[0]
    out: Points = points @ rotation.T + pose[:3]
    return out


def _points(points: Points) -> str:
    """JSON list of foxglove.Point3 / Vector3 in metres for (M, 3) points in mm."""
    return ",".join('{"x":%.6f,"y":%.6f,"z":%.6f}' % (x, y, z) for x, y, z in (points / 1000.0).tolist())


def _colour(name: str) -> str:
    return '{"r":%g,"g":%g,"b":%g,"a":%g}' % COLOURS[name]


_IDENTITY = '{"position":{"x":0,"y":0,"z":0},"orientation":{"x":0,"y":0,"z":0,"w":1}}'
_LOOP, _SEGMENTS = 1, 2  # foxglove.LineType LINE_LOOP, LINE_LIST


def _line(points: Points, kind: int, colour: str, colours: Sequence[str] = ()) -> str:
    return ('{"type":%d,"pose":%s,"thickness":%g,"scale_invariant":false,"points":[%s],"color":%s,'
            '"colors":[%s],"indices":[]}' % (kind, _IDENTITY, LINE_MM / 1000.0, _points(points), _colour(colour),
                                            ",".join(_colour(c) for c in colours)))


def _spheres(points: Points, size_mm: float, colour: str) -> list[str]:
    size, rgba = f'{{"x":{size_mm / 1000.0:g},"y":{size_mm / 1000.0:g},"z":{size_mm / 1000.0:g}}}', _colour(colour)
    return ['{"pose":{"position":%s,"orientation":{"x":0,"y":0,"z":0,"w":1}},"size":%s,"color":%s}'
            % (point, size, rgba) for point in _points(points).replace("},{", "}\n{").split("\n")] if len(points) else []


def _text(where_mm: NDArray[np.float64], text: str, colour: str) -> str:
    return ('{"pose":{"position":%s,"orientation":{"x":0,"y":0,"z":0,"w":1}},"billboard":true,"font_size":14,'
            '"scale_invariant":true,"color":%s,"text":%s}' % (_points(where_mm[None, :]), _colour(colour),
                                                              json.dumps(text)))


def _entity(entity_id: str, stamp: str, lines: Sequence[str] = (), spheres: Sequence[str] = (),
            texts: Sequence[str] = ()) -> str:
    return ('{"timestamp":%s,"frame_id":"%s","id":"%s","lifetime":{"sec":0,"nsec":0},"frame_locked":false,'
            '"metadata":[],"arrows":[],"cubes":[],"spheres":[%s],"cylinders":[],"lines":[%s],"triangles":[],'
            '"texts":[%s],"models":[]}' % (stamp, fmt.BASE_FRAME, entity_id, ",".join(spheres), ",".join(lines),
                                           ",".join(texts)))


class SceneEncoder:
    """Encodes snapshots of one geometry as foxglove.SceneUpdate JSON bytes; the static parts are made once."""

    def __init__(self, geometry: Geometry) -> None:
        self.geometry = geometry
        self._base = _entity("base", "%s", [_line(geometry.base, _LOOP, "base")],
                             _spheres(geometry.base, JOINT_MM, "base"))
        self._accuracy: tuple[bytes, str] | None = None  # (pose bytes, label) of the last prediction

    def encode(self, snapshot: RigSnapshot) -> bytes:
        """The SceneUpdate of one snapshot (metres, frame base), as JSON bytes ready for the log and viewers."""
        geometry = self.geometry
        stamp = '{"sec":%d,"nsec":%d}' % divmod(snapshot.time_ns, 1_000_000_000)
        entities = [self._base % stamp]
        if snapshot.measured is not None:
            joints = platform_points(geometry.platform, snapshot.measured)
            states = leg_states(geometry, snapshot.measured, snapshot.drive_states)
            ends = np.empty((12, 3))
            ends[0::2], ends[1::2] = geometry.base, joints
            entities.append(_entity("platform", stamp, [_line(joints, _LOOP, "platform")],
                                    _spheres(joints, JOINT_MM, "platform")))
            labels = [_text((geometry.base[k] + joints[k]) / 2.0, f"leg {k + 1}: {state}", state)
                      for k, state in enumerate(states)]
            entities.append(_entity("legs", stamp, [_line(ends, _SEGMENTS, "unknown",
                                                          [s for s in states for _ in (0, 1)])], texts=labels))
            label = self._accuracy_label(snapshot.measured)
            if label is not None:
                entities.append(_entity("accuracy", stamp, texts=[_text(joints.mean(axis=0), label, "accuracy")]))
        if snapshot.balls_measured is not None and len(snapshot.balls_measured):
            entities.append(_entity("balls/measured", stamp,
                                    spheres=_spheres(snapshot.balls_measured, BALL_MM, "measured")))
            predicted = self._predicted_balls(snapshot)
            if predicted is not None:
                entities.append(_entity("balls/predicted", stamp, spheres=_spheres(predicted, BALL_MM, "predicted")))
        if snapshot.probe_points is not None and len(snapshot.probe_points):
            entities.append(_entity("cmm/points", stamp, spheres=_spheres(snapshot.probe_points, PROBE_MM, "probe")))
        if snapshot.commanded is not None:
            ghost = platform_points(geometry.platform, snapshot.commanded)
            ends = np.empty((12, 3))
            ends[0::2], ends[1::2] = geometry.base, ghost
            entities.append(_entity("commanded", stamp, [_line(ghost, _LOOP, "ghost"),
                                                         _line(ends, _SEGMENTS, "ghost")]))
        return ('{"deletions":[],"entities":[%s]}' % ",".join(entities)).encode()

    def _accuracy_label(self, pose: NDArray[np.float64]) -> str | None:
        """The predicted 1σ pose error at `pose` (µm, arcsec), or None without a covariance; kept while still."""
        if self.geometry.covariance is None:
            return None
        key = np.round(np.asarray(pose, dtype=np.float64), 4).tobytes()  # 0.1 µm, 0.1 mrad
        if self._accuracy is None or self._accuracy[0] != key:
            accuracy = predict_accuracy(self.geometry, np.asarray(pose)[None])
            if accuracy.status[0] != INSIDE:
                label = f"predicted accuracy: {accuracy.status[0]}, not extrapolated"
            else:
                label = (f"predicted 1σ: {accuracy.sigma_position_um[0]:.3g} µm, "
                         f"{accuracy.sigma_orientation_arcsec[0]:.3g} arcsec")
            self._accuracy = (key, label)
        return self._accuracy[1]

    def _predicted_balls(self, snapshot: RigSnapshot) -> Points | None:
        """The platform balls where the geometry puts them for the last sample's readings (FK), or None."""
        if snapshot.sample_readings is None:
            return None
        try:
            pose = forward_kinematics(self.geometry, snapshot.sample_readings, snapshot.measured)
        except FKError:
            return None
        return platform_points(self.geometry.balls_platform, pose)


def scene_update(geometry: Geometry, snapshot: RigSnapshot) -> dict[str, Any]:
    """The foxglove.SceneUpdate of one snapshot as a dict (for reading and tests; the log takes the bytes)."""
    decoded: dict[str, Any] = json.loads(SceneEncoder(geometry).encode(snapshot))
    return decoded
