"""The MCAP log format: topics, schemas, message builders and the (damage-tolerant) reader.

The one module that defines the log; the writer (hil.log.writer) and every reader import it.
All messages are JSON (message encoding `json`, schema encoding `jsonschema`). Foxglove topics follow
Foxglove's conventions (metres, quaternions [x, y, z, w]); the project's own topics hold mm and degrees
like every file of the project. Log times are `time.time_ns()`; payloads also carry `t_ns`, the controller's
`time.monotonic_ns()`. See docs/log-format.md.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from kinematics import Pose, pose_to_display, quaternion_xyzw

PROFILE = "stewart-hil"
FORMAT_VERSION = "1"
BASE_FRAME = "base"
PLATFORM_FRAME = "platform"
COMMANDED_FRAME = "platform_commanded"

# Topics and the schema name each one carries.
TOPIC_CAN_RX = "/can/rx"
TOPIC_CAN_TX = "/can/tx"
TOPIC_READINGS = "/legs/readings"
TOPIC_SETPOINTS = "/legs/setpoints"
TOPIC_POSE = "/platform/pose"
TOPIC_POSE_SETPOINT = "/platform/setpoint"
TOPIC_TF = "/tf"
TOPIC_TIMING = "/loop/timing"
TOPIC_CMM_BALLS = "/cmm/balls"
TOPIC_CMM_POINTS = "/cmm/points"
TOPIC_CMM_POSE = "/cmm/pose"
TOPIC_SAMPLES = "/calibration/sample"
TOPIC_EVENTS = "/events"
TOPIC_STATE = "/controller/state"
TOPIC_SCENE = "/scene"
TOPIC_BUS_LOAD = "/can/bus_load"
TOPIC_FOLLOW = "/follow/cycle"
TOPIC_FOLLOW_STREAM = "/follow/stream"

LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5

_TIME = {"type": "object", "title": "time", "required": ["sec", "nsec"], "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "required": ["x", "y", "z"],
         "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "required": ["x", "y", "z", "w"],
         "properties": {k: {"type": "number"} for k in "xyzw"}}
_NUMBERS6 = {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}


def _object(title: str, properties: Mapping[str, Any], required: Sequence[str] | None = None) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": dict(properties),
            "required": list(properties if required is None else required)}


_POSE = _object("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})
_COLOR = _object("foxglove.Color", {k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"})
_PRIMITIVES = {"arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"}
_SCENE_ENTITY = _object("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": _TIME, "frame_locked": {"type": "boolean"}, "metadata": {"type": "array"},
    "spheres": {"type": "array", "items": _object("foxglove.SpherePrimitive",
                                                  {"pose": _POSE, "size": _VEC3, "color": _COLOR})},
    "lines": {"type": "array", "items": _object("foxglove.LinePrimitive", {
        "type": {"type": "integer", "minimum": 0, "maximum": 2}, "pose": _POSE, "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": {"type": "integer"}}})},
    "texts": {"type": "array", "items": _object("foxglove.TextPrimitive", {
        "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
        "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}})},
    **{k: {"type": "array"} for k in sorted(_PRIMITIVES - {"spheres", "lines", "texts"})}})

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.SceneUpdate": _object("foxglove.SceneUpdate", {
        "deletions": {"type": "array"}, "entities": {"type": "array", "items": _SCENE_ENTITY}}),
    "foxglove.PoseInFrame": _object("foxglove.PoseInFrame", {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": _object("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})}),
    "foxglove.FrameTransform": _object("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}),
    "foxglove.Log": _object("foxglove.Log", {
        "timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0}}),
    "stewart.CanFrames": _object("stewart.CanFrames", {
        "t_ns": {"type": "integer", "description": "cycle deadline"},
        "frames": {"type": "array", "items": _object("stewart.CanFrame", {
            "t_ns": {"type": "integer"}, "id": {"type": "integer"},
            "data": {"type": "string", "description": "payload as hex"}})}}),
    "stewart.BusLoad": _object("stewart.BusLoad", {
        "t_ns": {"type": "integer"},
        "buses": {"type": "array", "minItems": 1, "items": _object("stewart.BusLoadOfBus", {
            "bus": {"type": "string"},
            "computed_pct": {"type": "number", "minimum": 0, "description": "worst-case stuffing, at the loop rate"},
            "measured_pct": {"type": "number", "minimum": 0,
                             "description": "the frames the host saw and sent in the last second, same stuffing"}})}},
        ["buses"]),
    "stewart.LegReadings": _object("stewart.LegReadings", {
        "t_ns": {"type": "integer"}, "readings_mm": _NUMBERS6,
        "age_ns": {"type": "array", "items": {"type": "integer"}}}),
    "stewart.LegSetpoints": _object("stewart.LegSetpoints", {"t_ns": {"type": "integer"}, "setpoints_mm": _NUMBERS6}),
    "stewart.LoopTiming": _object("stewart.LoopTiming", {
        "t_ns": {"type": "integer"}, "cycle": {"type": "integer"}, "lateness_ns": {"type": "integer"},
        "work_ns": {"type": "integer"}, "overruns_in_a_row": {"type": "integer"}}),
    "stewart.ControllerState": _object("stewart.ControllerState", {
        "t_ns": {"type": "integer"}, "state": {"type": "string"}, "previous": {"type": "string"},
        "reason": {"type": "string"}}),
    "stewart.CmmMeasurement": _object("stewart.CmmMeasurement", {
        "t_ns": {"type": "integer"}, "pose_id": {"type": "integer"},
        "balls_mm": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "number"}}},
        "frame": {"type": "string"},
        "fits": {"type": "object", "description": "probing CMMs: the sphere fit of each ball",
                 "additionalProperties": _object("stewart.SphereFit", {
                     "radius_mm": {"type": "number", "description": "of the tip-centre sphere: ball + tip"},
                     "rms_mm": {"type": "number"}, "sigma_mm": {"type": "array", "items": {"type": "number"}},
                     "points": {"type": "integer"}})}}, ["t_ns", "pose_id", "balls_mm", "frame"]),
    "stewart.CmmPoints": _object("stewart.CmmPoints", {
        "t_ns": {"type": "integer"}, "pose_id": {"type": "integer", "description": "-1: the registration"},
        "frame": {"type": "string"},
        "points": {"type": "array", "items": _object("stewart.CmmPoint", {
            "ball": {"type": "string"}, "t_ns": {"type": "integer", "description": "when it was answered"},
            "nominal_mm": {"type": "array", "items": {"type": "number"}},
            "normal": {"type": "array", "items": {"type": "number"}, "description": "outward; the probe came "
                                                                                    "along -normal"},
            "point_mm": {"type": ["array", "null"], "items": {"type": "number"},
                         "description": "the reported tip centre; null when the PtMeas failed"},
            "point_base_mm": {"type": ["array", "null"], "items": {"type": "number"},
                              "description": "the same in the base frame (not in the registration's own)"},
            "tip_radius_mm": {"type": "number"},
            "outcome": {"type": "string", "description": "ok, or the I++ error number"}},
            ["ball", "t_ns", "nominal_mm", "normal", "point_mm", "tip_radius_mm", "outcome"])}}),
    "stewart.CalibrationSample": _object("stewart.CalibrationSample", {
        "t_ns": {"type": "integer"}, "pose_id": {"type": "integer"}, "readings_mm": _NUMBERS6,
        "pose_mm_deg": _NUMBERS6, "covariance": {"type": "array", "items": {"type": "number"},
                                                  "description": "6x6 row-major, mm and rad"},
        "fit_rms_mm": {"type": "number"}, "commanded_mm_deg": _NUMBERS6,
        "balls_base_mm": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}),
    "stewart.FollowCycle": _object("stewart.FollowCycle", {
        "t_ns": {"type": "integer", "description": "cycle deadline"},
        "sequence": {"type": "integer", "description": "of the sample followed; -1 before the first"},
        "mode": {"type": "string", "enum": ["WAITING", "FOLLOWING", "BRAKING", "HELD"]},
        "streamed_mm_deg": {"type": ["array", "null"], "items": {"type": "number"},
                            "description": "the pose aimed at: the sample (extrapolated with --predict)"},
        "limited_mm_deg": _NUMBERS6, "measured_mm_deg": {"type": ["array", "null"], "items": {"type": "number"}},
        "error_mm_deg": {"type": ["array", "null"], "items": {"type": "number"},
                         "description": "tracking error: streamed - measured"},
        "latency_ns": {"type": "integer", "description": "arrival to set-point sent of a sample followed for "
                                                         "the first time this cycle; -1 otherwise"},
        "refused": {"type": "string", "description": "why this cycle's new sample was refused, or empty"}}),
}

TOPIC_SCHEMAS: dict[str, str] = {
    TOPIC_CAN_RX: "stewart.CanFrames", TOPIC_CAN_TX: "stewart.CanFrames",
    TOPIC_READINGS: "stewart.LegReadings", TOPIC_SETPOINTS: "stewart.LegSetpoints",
    TOPIC_POSE: "foxglove.PoseInFrame", TOPIC_POSE_SETPOINT: "foxglove.PoseInFrame",
    TOPIC_TF: "foxglove.FrameTransform", TOPIC_TIMING: "stewart.LoopTiming",
    TOPIC_CMM_BALLS: "stewart.CmmMeasurement", TOPIC_CMM_POINTS: "stewart.CmmPoints",
    TOPIC_CMM_POSE: "foxglove.PoseInFrame",
    TOPIC_SAMPLES: "stewart.CalibrationSample", TOPIC_EVENTS: "foxglove.Log",
    TOPIC_STATE: "stewart.ControllerState", TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_BUS_LOAD: "stewart.BusLoad",
    TOPIC_FOLLOW: "stewart.FollowCycle", TOPIC_FOLLOW_STREAM: "foxglove.PoseInFrame",
}

# Metadata record names.
META_GEOMETRY = "geometry"  # {"toml": ..., "path": ...}
META_CONFIG = "config"  # run configuration, str -> str
META_SOFTWARE = "software"  # {"name", "version", "format"}
RECORD_SIZE_LIMIT = 64 * 1024 * 1024  # our chunks are <= 1 MiB; a larger length is damage
META_CAMPAIGN = "campaign"  # {"poses_csv": text of the planned poses, "count": N}


class LogFormatError(Exception):
    """The log cannot be read: not MCAP, or damaged before any usable record. Says what to do."""


def stamp(time_ns: int) -> dict[str, int]:
    """Foxglove time {sec, nsec} of a time in ns."""
    return {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000}


def pose_in_frame(pose: Pose, time_ns: int, frame_id: str = BASE_FRAME) -> dict[str, Any]:
    """A foxglove.PoseInFrame (metres, quaternion) for a pose in mm and rad."""
    return _pose_in_frame(_metres_and_quaternion(pose), time_ns, frame_id)


def frame_transform(pose: Pose, time_ns: int, child_frame: str = PLATFORM_FRAME) -> dict[str, Any]:
    """A foxglove.FrameTransform base -> `child_frame` (metres, quaternion) for a pose in mm and rad."""
    return _frame_transform(_metres_and_quaternion(pose), time_ns, child_frame)


def pose_and_transform(pose: Pose, time_ns: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """`pose_in_frame` and `frame_transform` of one pose, converted once (the loop logs both every cycle)."""
    converted = _metres_and_quaternion(pose)
    return _pose_in_frame(converted, time_ns, BASE_FRAME), _frame_transform(converted, time_ns, PLATFORM_FRAME)


def _pose_in_frame(converted: list[float], time_ns: int, frame_id: str) -> dict[str, Any]:
    x, y, z, qx, qy, qz, qw = converted
    return {"timestamp": stamp(time_ns), "frame_id": frame_id, "pose": {
        "position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


def _frame_transform(converted: list[float], time_ns: int, child_frame: str) -> dict[str, Any]:
    x, y, z, qx, qy, qz, qw = converted
    return {"timestamp": stamp(time_ns), "parent_frame_id": BASE_FRAME, "child_frame_id": child_frame,
            "translation": {"x": x, "y": y, "z": z}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}


def _metres_and_quaternion(pose: Pose) -> list[float]:
    """x, y, z in m and the quaternion x, y, z, w of a pose in mm and rad, as Python floats (cheap to hand over)."""
    x, y, z, roll, pitch, yaw = np.asarray(pose, dtype=np.float64).tolist()
    return [x / 1000.0, y / 1000.0, z / 1000.0, *quaternion_xyzw(roll, pitch, yaw)]


def log_event(message: str, time_ns: int, level: int = LOG_INFO, name: str = "stewart") -> dict[str, Any]:
    """A foxglove.Log record for an event or a state change."""
    return {"timestamp": stamp(time_ns), "level": level, "message": message, "name": name, "file": "", "line": 0}


def sample_message(pose_id: int, readings_mm: np.ndarray, pose: Pose, covariance: np.ndarray, fit_rms_mm: float,
                   commanded: Pose, balls_base_mm: np.ndarray, t_ns: int) -> dict[str, Any]:
    """A stewart.CalibrationSample: readings (mm), fitted pose and command (mm, degrees), covariance (mm, rad)."""
    return {"t_ns": t_ns, "pose_id": int(pose_id), "readings_mm": [float(v) for v in readings_mm],
            "pose_mm_deg": pose_to_display(pose).tolist(), "covariance": np.asarray(covariance).ravel().tolist(),
            "fit_rms_mm": float(fit_rms_mm), "commanded_mm_deg": pose_to_display(commanded).tolist(),
            "balls_base_mm": np.asarray(balls_base_mm).tolist()}


def encode(payload: Mapping[str, Any] | bytes) -> bytes:
    """JSON bytes of a message payload (numpy scalars allowed); bytes are taken as JSON already encoded."""
    if isinstance(payload, bytes):
        return payload
    return json.dumps(payload, separators=(",", ":"), default=json_default).encode()


class CanFrames:
    """The "frames" of a /can/rx or /can/tx message as the loop collects them, (time.monotonic_ns(), CAN id, data)
    tuples; the encoder writes them as [{"t_ns", "id", "data": hex}] (`json_default`), in the log writer's
    process, so the loop's thread makes no dict per frame and the hand-over pickles plain tuples."""

    __slots__ = ("frames",)

    def __init__(self, frames: list[tuple[int, int, bytes]]) -> None:
        self.frames = frames

    def __reduce__(self) -> tuple[type[CanFrames], tuple[list[tuple[int, int, bytes]]]]:
        return CanFrames, (self.frames,)

    def as_json(self) -> list[dict[str, Any]]:
        """The frames as the log has them."""
        return [{"t_ns": t, "id": can_id, "data": data.hex()} for t, can_id, data in self.frames]


def json_default(value: Any) -> Any:
    """json.dumps default for numpy scalars and arrays, and CanFrames."""
    if isinstance(value, CanFrames):
        return value.as_json()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot log {type(value).__name__}")


@dataclass
class LogMessage:
    """One decoded message: topic, log time (ns) and the JSON payload."""

    topic: str
    log_time_ns: int
    payload: dict[str, Any]


@dataclass
class LogContents:
    """What a log holds up to its first damage: messages by topic, metadata, and how reading ended."""

    messages: dict[str, list[LogMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # the footer was reached
    damage: str = ""  # why reading stopped early, if it did
    undecodable: int = 0  # messages whose JSON did not parse (skipped)

    def topic(self, name: str) -> list[LogMessage]:
        """Messages on one topic, in file order."""
        return self.messages.get(name, [])


def iter_records(stream: IO[bytes]) -> Iterator[Any]:
    """Records of an MCAP stream, chunks decompressed; stops with McapError/EOFError-derived errors on damage."""
    yield from StreamReader(stream, skip_magic=False, emit_chunks=False, validate_crcs=True,
                            record_size_limit=RECORD_SIZE_LIMIT).records


def read_log(path: str | os.PathLike[str], topics: Sequence[str] | None = None) -> LogContents:
    """Read every complete record up to the first damage (a truncated or corrupted tail is reported, not raised)."""
    source = os.fspath(path)
    contents = LogContents()
    channels: dict[int, str] = {}
    wanted = set(topics) if topics is not None else None
    try:
        handle = open(source, "rb")  # noqa: SIM115 - closed by the with-block below
    except OSError as error:
        raise LogFormatError(f"{source}: cannot open the log: {error.strerror}. Fix: give an existing .mcap file") from None
    records = 0
    with handle:
        try:
            for record in iter_records(handle):
                records += 1
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is None or (wanted is not None and topic not in wanted):
                        continue
                    try:
                        payload = json.loads(record.data)
                    except (ValueError, UnicodeDecodeError):
                        contents.undecodable += 1
                        continue
                    if not isinstance(payload, dict):
                        contents.undecodable += 1
                        continue
                    contents.messages.setdefault(topic, []).append(LogMessage(topic, record.log_time, payload))
                elif isinstance(record, Metadata):
                    contents.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Schema):
                    continue
            contents.complete = True
        except (McapError, EOFError, ValueError, KeyError, IndexError, OverflowError, MemoryError) as error:
            contents.damage = f"{type(error).__name__}: {error}"
        except Exception as error:  # the mcap reader raises assorted errors on corrupt bytes
            contents.damage = f"{type(error).__name__}: {error}"
    if records == 0:
        raise LogFormatError(f"{source}: not an MCAP log, or damaged at its very start ({contents.damage}). "
                             "Fix: give a log written by 'stewart run'")
    return contents


def samples_from_messages(messages: Sequence[LogMessage]) -> Any:
    """A calibration SampleSet from stewart.CalibrationSample messages, one per pose id (the first wins)."""
    from calibration import SampleSet

    seen: set[int] = set()
    rows = []
    for message in messages:
        p = message.payload
        try:
            pose_id = int(p["pose_id"])
            if pose_id in seen:
                continue
            readings = np.array(p["readings_mm"], dtype=np.float64).reshape(6)
            pose = np.array(p["pose_mm_deg"], dtype=np.float64).reshape(6)
            covariance = np.array(p["covariance"], dtype=np.float64).reshape(6, 6)
            balls = np.array(p["balls_base_mm"], dtype=np.float64).reshape(-1, 3)
            commanded = np.array(p.get("commanded_mm_deg", [np.nan] * 6), dtype=np.float64).reshape(6)
        except (KeyError, TypeError, ValueError):
            continue
        seen.add(pose_id)
        rows.append((pose_id, readings, pose, covariance, balls, commanded))
    pose_rad = np.array([r[2] for r in rows]).reshape(-1, 6)
    pose_rad[:, 3:] = np.radians(pose_rad[:, 3:])
    ball_counts = {r[4].shape[0] for r in rows}
    return SampleSet(
        readings=np.array([r[1] for r in rows]).reshape(-1, 6),
        poses=pose_rad,
        covariances=np.array([r[3] for r in rows]).reshape(-1, 6, 6),
        balls=np.array([r[4] for r in rows]) if len(ball_counts) == 1 and rows else None,
        extra={"pose_id": tuple(str(r[0]) for r in rows)},
    )


def read_samples(path: str | os.PathLike[str]) -> Any:
    """The calibration samples (a calibration SampleSet) of a log, recovered up to any damage."""
    from calibration.errors import CalibrationError

    contents = read_log(path, [TOPIC_SAMPLES])
    samples = samples_from_messages(contents.topic(TOPIC_SAMPLES))
    if len(samples) == 0:
        why = f" (reading stopped early: {contents.damage})" if contents.damage else ""
        raise CalibrationError(f"{os.fspath(path)}: the log holds no calibration samples{why}. "
                               "Fix: run a campaign with 'stewart run' first")
    return samples
