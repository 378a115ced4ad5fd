"""The scene labels the predicted accuracy at the current pose when the geometry carries a covariance."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from calibration.accuracy import predict_accuracy
from hil.view.scene import RigSnapshot, SceneEncoder, scene_update
from kinematics import ParameterCovariance, load_geometry
from tests.helpers import DEFAULT_GEOMETRY
from tests.hil.test_hil_scene import entity, validate_foxglove

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)
NAMES = ("leg1.offset", "leg2.offset", "leg3.offset", "leg4.offset", "leg5.offset", "leg6.offset")
CALIBRATED = replace(GEOMETRY, covariance=ParameterCovariance("leg*.offset", NAMES, np.eye(6) * 0.002**2))
POSE = np.array([40.0, -25.0, 1830.0, 0.03, -0.02, 0.05])


def test_the_label_shows_the_predicted_sigma_at_the_current_pose() -> None:
    update = scene_update(CALIBRATED, RigSnapshot(5, POSE, None, ["ENABLED"] * 6))
    validate_foxglove("foxglove.SceneUpdate", update)
    text = entity(update, "accuracy")["texts"][0]["text"]
    expected = predict_accuracy(CALIBRATED, POSE[None])
    assert text == (f"predicted 1σ: {expected.sigma_position_um[0]:.3g} µm, "
                    f"{expected.sigma_orientation_arcsec[0]:.3g} arcsec")
    assert 1.0 < expected.sigma_position_um[0] < 10.0  # 2 µm per offset moves the platform by µm, not mm


def test_outside_the_workspace_it_says_so_and_without_covariance_there_is_no_label() -> None:
    encoder = SceneEncoder(CALIBRATED)
    outside = POSE + np.array([500.0, 0, 0, 0, 0, 0])
    update = json.loads(encoder.encode(RigSnapshot(5, outside, None, ["ENABLED"] * 6)))
    assert "outside workspace" in entity(update, "accuracy")["texts"][0]["text"]
    plain = scene_update(GEOMETRY, RigSnapshot(5, POSE, None, ["ENABLED"] * 6))
    assert "accuracy" not in {e["id"] for e in plain["entities"]}


def test_the_campaign_report_gives_the_predicted_accuracy_over_the_plan() -> None:
    from hil.cli.run import accuracy_report

    poses = np.stack([GEOMETRY.home, POSE])
    assert accuracy_report("nominal.toml", GEOMETRY, poses) == ""
    report = accuracy_report("cal.toml", CALIBRATED, poses)
    worst = predict_accuracy(CALIBRATED, poses).sigma_position_um.max()
    assert report.startswith("cal.toml, at the plan's poses: predicted pose error (1σ) at 2 poses")
    assert f"worst {worst:.4g} µm" in report
