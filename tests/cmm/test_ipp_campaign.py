"""Campaigns through the I++ CMM: the simulator's I++ server holds the balls at the hidden truth, the client
probes and fits them, and the log calibrates; the server counts no violation and the session ends."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
from mcap.reader import make_reader

from calibration.identify import identify
from drivers.cmm import IppSettings
from hil.campaign import CampaignConfig
from hil.log import format as fmt
from hil.run import run_session, write_default_poses
from hil.session import Endpoints
from kinematics import forward_kinematics, load_geometry
from sim_backend import PlantConfig, SimConfig, Simulator
from tests.helpers import DEFAULT_GEOMETRY, campaign_poses, stewart
from tests.hil.test_hil_campaign import pose_error_rms

NOMINAL = load_geometry(DEFAULT_GEOMETRY)


def test_an_ipp_campaign_with_faults_completes_and_calibrates(tmp_path: Path) -> None:
    config = SimConfig(transport="virtual", channel="ipp-campaign", seed=11, cmm="ipp",
                       plant=PlantConfig(cmm_time_s=0.05))
    log = tmp_path / "run.mcap"
    with Simulator(config) as sim:
        info = sim.endpoints()
        assert info["cmm_port"].startswith("ipp://127.0.0.1:")
        endpoints = dataclasses.replace(Endpoints.from_json(info), ipp=IppSettings())
        guess = info["cmm_frame_guess"]
        campaign = CampaignConfig(cmm_frame_guess=(*guess[:3], *np.radians(guess[3:])))
        sim.ipp_fault(surface_not_found=1)  # in the registration: cleared, the point retried

        def after_sample(done: int, text: str) -> None:
            if done == 4:
                sim.ipp_fault(drop=1)  # the next pose: the connection goes, the retry reconnects
            if done == 8:
                sim.ipp_fault(surface_not_found=1)  # in a pose's measurement: cleared, the point retried

        report = run_session(endpoints, NOMINAL, campaign_poses(), list(range(12)), log, campaign=campaign, progress=False,
                             on_sample=after_sample)
        stats = sim.ipp_stats()
        truth = sim.true_geometry
    assert report.result.taken == list(range(12)) and not report.result.interrupted, (report.result.skipped,
                                                                                      report.result.interrupted)
    assert stats["violations"] == {} and stats["sessions_ended"] == 1 and stats["connections"] == 2
    assert stats["errors"] == {"1006": 2}
    result = identify(NOMINAL, fmt.read_samples(log), "48")
    before, after = pose_error_rms(NOMINAL, truth), pose_error_rms(result.geometry, truth)
    assert before > 0.5 and after < 0.01 * before
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        validators = {name: jsonschema.validators.validator_for(schema)(schema) for name, schema in schemas.items()}
        messages: dict[str, list[dict[str, Any]]] = {fmt.TOPIC_CMM_POINTS: [], fmt.TOPIC_CMM_BALLS: [],
                                                     fmt.TOPIC_SCENE: []}
        for _, channel, message in reader.iter_messages(topics=list(messages)):
            payload = json.loads(message.data)
            validators[fmt.TOPIC_SCHEMAS[channel.topic]].validate(payload)
            messages[channel.topic].append(payload)
    registration = [m for m in messages[fmt.TOPIC_CMM_POINTS] if m["pose_id"] == -1]
    assert len(registration) == 3 and {p["ball"] for p in registration[0]["points"]} == {"B1", "B2", "B3", "B4"}
    for balls in messages[fmt.TOPIC_CMM_BALLS]:
        for fit in balls["fits"].values():
            assert abs(fit["radius_mm"] - 11.5) < 0.005 and fit["points"] == 5
    outcomes = [p["outcome"] for m in messages[fmt.TOPIC_CMM_POINTS] for p in m["points"]]
    assert outcomes.count("1006") == 2
    last = messages[fmt.TOPIC_CMM_POINTS][-1]["points"]
    for point in last:  # the scene's probed points: each on its ball's tip-centre sphere, base frame
        if point["point_base_mm"] is not None:
            assert abs(np.linalg.norm(np.array(point["point_mm"]) - np.array(
                messages[fmt.TOPIC_CMM_BALLS][-1]["balls_mm"][point["ball"]])) - 11.5) < 0.005
    shown = [e for e in messages[fmt.TOPIC_SCENE][-1]["entities"] if e["id"] == "cmm/points"]
    assert len(shown) == 1 and len(shown[0]["spheres"]) == len(last)


def test_stewart_run_sim_cmm_ipp_measures_each_pose_through_the_command_line(tmp_path: Path) -> None:
    """The command line's I++ path (`--sim-cmm ipp`, `--cmm-tool`): that such a log calibrates is the campaign
    above; here a few poses, each measured where the platform went (by FK of its readings, within what the
    nominal geometry is off the truth)."""
    poses, log, truth = tmp_path / "poses.csv", tmp_path / "run.mcap", tmp_path / "truth.toml"
    write_default_poses(poses, campaign_poses()[:3])
    done = stewart("run", "--sim", "--sim-cmm", "ipp", "--poses", str(poses), "-o", str(log), "--sim-truth",
                   str(truth), "--realtime", "0", "--no-progress", "--cmm-tool", "Probe1")
    assert done.returncode == 0, done.stderr
    assert "3 samples (0 carried over), 0 skipped" in done.stdout, done.stdout + done.stderr
    samples = fmt.read_samples(log)
    for readings, pose in zip(samples.readings, samples.poses, strict=True):
        off = forward_kinematics(NOMINAL, readings, pose) - pose
        assert np.abs(off[:3]).max() < 10.0 and np.degrees(np.abs(off[3:])).max() < 0.5, off
