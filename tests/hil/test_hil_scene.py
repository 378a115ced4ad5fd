"""The rig in Foxglove's 3D panel: SceneUpdate messages built from the geometry in use, valid by Foxglove's schemas."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import jsonschema
import numpy as np
import pytest

from hil.log import format as fmt
from hil.view import LogFanout, ScenePublisher
from hil.view.layout import layout_json
from hil.view.scene import COLOURS, RigSnapshot, leg_states, platform_points, scene_update
from kinematics import load_geometry, readings_from_poses
from tests.helpers import DEFAULT_GEOMETRY

SCHEMA_DIR = Path(__file__).parents[1] / "schemas" / "foxglove"
GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
POSE = np.array([40.0, -25.0, 1830.0, 0.03, -0.02, 0.05])


def official_schema(name: str) -> dict[str, Any]:
    """Foxglove's own JSON schema for `foxglove.NAME` (vendored, see schemas/foxglove/README.md)."""
    loaded: dict[str, Any] = json.loads((SCHEMA_DIR / f"{name.removeprefix('foxglove.')}.json").read_text())
    return loaded


@functools.cache
def official_validator(name: str) -> Any:
    """A checked validator of Foxglove's schema `name`, built once (jsonschema.validate builds one per call)."""
    schema = official_schema(name)
    validator = jsonschema.validators.validator_for(schema)
    validator.check_schema(schema)
    return validator(schema)


def validate_foxglove(schema_name: str, payload: dict[str, Any]) -> None:
    official_validator(schema_name).validate(payload)


def entity(update: dict[str, Any], entity_id: str) -> dict[str, Any]:
    found: dict[str, Any] = next(e for e in update["entities"] if e["id"] == entity_id)
    return found


def test_the_scene_draws_six_legs_between_the_joints_in_metres() -> None:
    sample = np.array([20.0, 10.0, 1810.0, 0.01, 0.0, -0.02])
    balls = platform_points(GEOMETRY.balls_platform, sample)
    snapshot = RigSnapshot(1_000_000_123, POSE, POSE + 1.0, ["ENABLED"] * 6, balls,
                           readings_from_poses(GEOMETRY, sample[None])[0])
    update = scene_update(GEOMETRY, snapshot)
    validate_foxglove("foxglove.SceneUpdate", update)
    legs = entity(update, "legs")["lines"][0]
    assert legs["type"] == 2 and len(legs["points"]) == 12  # LINE_LIST: six segments
    points = np.array([[p["x"], p["y"], p["z"]] for p in legs["points"]]) * 1000.0
    np.testing.assert_allclose(points[0::2], GEOMETRY.base, atol=1e-3)  # the scene resolves 1 µm
    np.testing.assert_allclose(points[1::2], platform_points(GEOMETRY.platform, POSE), atol=1e-3)
    lengths = np.linalg.norm(points[1::2] - points[0::2], axis=1)
    np.testing.assert_allclose(lengths - GEOMETRY.offset, readings_from_poses(GEOMETRY, POSE[None])[0], atol=2e-3)
    assert {e["id"] for e in update["entities"]} == {"base", "platform", "legs", "balls/predicted", "balls/measured",
                                                      "commanded"}
    assert all(e["frame_id"] == fmt.BASE_FRAME for e in update["entities"])
    predicted, measured = (np.array([[b["pose"]["position"][k] for k in "xyz"] for b in entity(update, n)["spheres"]])
                           for n in ("balls/predicted", "balls/measured"))
    np.testing.assert_allclose(predicted, measured, atol=2e-6)  # the geometry that made the readings: no gap (m)


def test_legs_are_coloured_by_drive_state_and_stroke_limit() -> None:
    states = ["ACTIVE", "HOLD", "FAULT_HOLD", None, "DISABLED", "FAULT_DISABLED"]  # CiA 408 state names
    at_limit = POSE.copy()
    assert leg_states(GEOMETRY, POSE, states) == ["active", "hold", "fault", "unknown", "off", "fault"]
    # a pose that drives every leg to its upper stroke end: all legs at limit, but a fault still shows as fault
    readings = readings_from_poses(GEOMETRY, at_limit[None])[0]
    stretched = dataclasses.replace(GEOMETRY, stroke=np.c_[GEOMETRY.stroke[:, 0], readings + 1.0])
    assert leg_states(stretched, POSE, states) == ["limit", "limit", "fault", "limit", "limit", "fault"]
    colours = entity(scene_update(GEOMETRY, RigSnapshot(0, POSE, None, states)), "legs")["lines"][0]["colors"]
    assert [tuple(c.values()) for c in colours[0::2]] == [COLOURS[s] for s in
                                                          ("active", "hold", "fault", "unknown", "off", "fault")]


def test_a_calibrated_geometry_draws_the_calibrated_rig() -> None:
    calibrated = dataclasses.replace(GEOMETRY, base=GEOMETRY.base + [[1.5, -0.5, 0.25]] * 6)
    snapshot = RigSnapshot(0, POSE, None, ["ENABLED"] * 6)
    nominal = np.array([[p["x"], p["y"], p["z"]] for p in entity(scene_update(GEOMETRY, snapshot),
                                                                   "base")["lines"][0]["points"]])
    shifted = np.array([[p["x"], p["y"], p["z"]] for p in entity(scene_update(calibrated, snapshot),
                                                                   "base")["lines"][0]["points"]])
    np.testing.assert_allclose((shifted - nominal) * 1000.0, [[1.5, -0.5, 0.25]] * 6, atol=2e-3)


def test_before_the_first_reading_only_the_base_and_the_balls_show() -> None:
    update = scene_update(GEOMETRY, RigSnapshot(5, None, None, [None] * 6, np.zeros((0, 3))))
    validate_foxglove("foxglove.SceneUpdate", update)
    assert [e["id"] for e in update["entities"]] == ["base"]


@pytest.mark.parametrize("name", ["foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.PoseInFrame",
                                  "foxglove.Log"])
def test_our_stored_schemas_accept_what_the_official_ones_accept(name: str) -> None:
    examples = {"foxglove.SceneUpdate": scene_update(GEOMETRY, RigSnapshot(7, POSE, POSE, ["HOLD"] * 6)),
                "foxglove.FrameTransform": fmt.frame_transform(POSE, 7, fmt.COMMANDED_FRAME),
                "foxglove.PoseInFrame": fmt.pose_in_frame(POSE, 7), "foxglove.Log": fmt.log_event("hello", 7)}
    validate_foxglove(name, examples[name])
    jsonschema.validate(examples[name], fmt.SCHEMAS[name])


def test_the_shipped_layout_is_the_generated_one_and_names_only_logged_fields() -> None:
    shipped = (Path(__file__).parents[2] / "docs" / "foxglove-layout.json").read_text()
    assert shipped == layout_json(), "regenerate it: python -m hil.view.layout > docs/foxglove-layout.json"
    document = json.loads(shipped)
    assert {k.split("!")[0] for k in document["configById"]} == {"3D", "Plot", "StateTransitions", "RosOut"}
    paths = [p["value"] for c in document["configById"].values() for p in c.get("paths", [])]
    assert len(paths) == 12 + 2 + 6 + 1
    for path in paths:
        topic, _, field = path.partition(".")
        schema = fmt.SCHEMAS[fmt.TOPIC_SCHEMAS[topic]]
        assert field.split("[")[0] in schema["properties"], path
    scene_topics = document["configById"]["3D!0000001"]["topics"]
    assert fmt.TOPIC_SCENE in scene_topics and all(t in fmt.TOPIC_SCHEMAS for t in scene_topics)


def test_the_ghost_is_the_pose_the_publisher_is_given_the_streamed_one_when_following() -> None:
    measured = np.array(GEOMETRY.home, dtype=np.float64)
    streamed = measured + np.array([12.0, 0, 0, 0, 0, 0])
    controller = SimpleNamespace(measured_pose=measured, commanded_pose=measured)
    log = LogFanout(SimpleNamespace(log=lambda *a: True, error=None))
    default = ScenePublisher(log, GEOMETRY, controller, lambda: [None] * 6).snapshot()
    following = ScenePublisher(log, GEOMETRY, controller, lambda: [None] * 6, ghost=lambda: streamed).snapshot()
    assert default.commanded is not None and following.commanded is not None
    np.testing.assert_allclose(default.commanded, measured)
    np.testing.assert_allclose(following.commanded, streamed)
    ghost = next(e for e in scene_update(GEOMETRY, following)["entities"] if e["id"] == "commanded")
    loop = np.array([[p["x"], p["y"], p["z"]] for p in ghost["lines"][0]["points"]]) * 1000.0
    np.testing.assert_allclose(loop, platform_points(GEOMETRY.platform, streamed), atol=1e-3)
