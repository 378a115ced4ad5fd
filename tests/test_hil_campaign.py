"""Campaigns on the simulator, in-process on the virtual bus and as a separate process over slcan-pty:
the samples in the log identify the hidden true geometry within the noise."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from calibration.identify import identify
from hil import logformat as fmt
from hil.campaign import CampaignConfig, CampaignError
from hil.controller import ControllerConfig
from hil.demo import calibration_poses
from hil.run import run_session
from hil.session import Endpoints, SimProcess
from kinematics import Geometry, forward_kinematics_batch, load_geometry, readings_from_poses
from sim_backend.plant import PlantConfig
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import DEFAULT_GEOMETRY

NOMINAL = load_geometry(DEFAULT_GEOMETRY)
POSES = calibration_poses(NOMINAL, 12, seed=4)
CONFIG = ControllerConfig(stale_cycles=25, overrun_limit=50)
CAMPAIGN = CampaignConfig(fault_resets=3)


@pytest.fixture(params=["virtual", "slcan-process"])
def platform(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Endpoints, Geometry]]:
    """A simulator with a random true geometry, and that truth (for evaluation only)."""
    if request.param == "virtual":
        with Simulator(SimConfig(transport="virtual", channel="campaign-test", seed=11,
                                 plant=PlantConfig(cmm_time_s=0.1))) as sim:
            yield Endpoints.from_json(sim.endpoints()), sim.true_geometry
    else:
        truth = tmp_path / "truth.toml"
        with SimProcess(seed=11, truth=truth, extra_args=("--cmm-time", "0.1")) as endpoints:
            yield endpoints, load_geometry(truth)


def pose_error_rms(model: Geometry, truth: Geometry) -> float:
    """RMS position error (mm) of FK with `model` over random workspace poses the truth reaches."""
    rng = np.random.default_rng(0)
    poses = rng.uniform(truth.workspace_min, truth.workspace_max, (300, 6))
    fk = forward_kinematics_batch(model, readings_from_poses(truth, poses), poses)
    assert fk.ok.all()
    return float(np.sqrt(np.mean((fk.poses[:, :3] - poses[:, :3]) ** 2)))


def test_twelve_pose_campaign_identifies_the_truth_within_the_noise(
        platform: tuple[Endpoints, Geometry], tmp_path: Path) -> None:
    endpoints, truth = platform
    log = tmp_path / "run.mcap"
    report = run_session(endpoints, NOMINAL, POSES, list(range(12)), log, campaign=CAMPAIGN,
                         controller_config=CONFIG, progress=False)
    assert report.result.taken == list(range(12)) and not report.result.interrupted
    samples = fmt.read_samples(log)
    assert samples.extra["pose_id"] == tuple(str(i) for i in range(12))
    result = identify(NOMINAL, samples, "48")
    assert 0.3 < result.reduced_chi2 < 3.0  # the residuals are the CMM noise, nothing else
    before, after = pose_error_rms(NOMINAL, truth), pose_error_rms(result.geometry, truth)
    assert before > 0.5 and after < 0.05 * before


def test_a_cmm_that_falls_silent_stops_the_campaign_instead_of_skipping_every_pose(tmp_path: Path) -> None:
    quick = CampaignConfig(cmm_timeout_s=0.3, cmm_tries=2)
    with Simulator(SimConfig(transport="virtual", channel="silent-cmm", seed=5,
                             plant=PlantConfig(cmm_time_s=0.05))) as sim:
        endpoints = Endpoints.from_json(sim.endpoints())
        report = run_session(endpoints, NOMINAL, POSES[:6], list(range(6)), tmp_path / "run.mcap", campaign=quick,
                             controller_config=CONFIG, progress=False,
                             on_sample=lambda *_: sim.cmm_fault(delay_s=30.0))  # silent after the first sample
        with pytest.raises(CampaignError, match="the CMM could not register its frame"):
            run_session(endpoints, NOMINAL, POSES[:6], list(range(6)), tmp_path / "again.mcap", campaign=quick,
                        controller_config=CONFIG, progress=False)
    assert report.result.taken == [0] and list(report.result.skipped) == [1]
    assert "the CMM is unavailable" in report.result.interrupted
    events = [m.payload["message"] for m in fmt.read_log(tmp_path / "run.mcap").topic(fmt.TOPIC_EVENTS)]
    assert any("campaign stopped at pose 1" in e for e in events)


def test_the_log_opens_in_mcap_and_its_poses_follow_the_foxglove_schema(tmp_path: Path) -> None:
    with Simulator(SimConfig(transport="virtual", channel="schema-test", seed=3,
                             plant=PlantConfig(cmm_time_s=0.05))) as sim:
        run_session(Endpoints.from_json(sim.endpoints()), NOMINAL, POSES[:2], [0, 1], tmp_path / "run.mcap",
                    campaign=CAMPAIGN, controller_config=CONFIG, progress=False)
    with open(tmp_path / "run.mcap", "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        counts: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            if schema.name.startswith("foxglove."):
                jsonschema.validate(json.loads(message.data), schemas[schema.name])
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas["foxglove.PoseInFrame"]["required"] == ["timestamp", "frame_id", "pose"]
    assert counts[fmt.TOPIC_POSE] > 100 and counts[fmt.TOPIC_TF] > 100 and counts[fmt.TOPIC_CMM_POSE] >= 2
    assert load_geometry_text(metadata[fmt.META_GEOMETRY]["toml"], tmp_path).same_as(NOMINAL)
    assert metadata[fmt.META_CAMPAIGN]["count"] == "2"


def load_geometry_text(text: str, folder: Path) -> Geometry:
    path = folder / "from-log.toml"
    path.write_text(text)
    return load_geometry(path)
