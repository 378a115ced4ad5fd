"""Campaigns on the in-process simulator (virtual bus): the samples in the log identify the hidden true geometry
within the noise; a stall of the loop during a measurement is ridden through and that pose measured again.
Default thresholds, no fault resets: the campaigns complete because the controller rides host stalls through,
not because they try again. The same identification over slcan to a separate simulator process is
tests/drivers/test_devices_campaign.py's CiA 408 campaign (and the demo's, tests/hil/test_hil_cli.py)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from calibration.identify import identify
from drivers.cmm.serial_cmm import CMMMeasurement
from hil.campaign import CampaignConfig, CampaignError, register_cmm, run_campaign
from hil.log import format as fmt
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig, State
from hil.loop.cycle import CycleController
from hil.run import run_session
from hil.session import Endpoints, open_hardware
from kinematics import Geometry, forward_kinematics_batch, load_geometry, readings_from_poses
from sim_backend.plant import PlantConfig
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import DEFAULT_GEOMETRY, campaign_poses

NOMINAL = load_geometry(DEFAULT_GEOMETRY)
CONFIG = ControllerConfig()
CAMPAIGN = CampaignConfig()


@pytest.fixture
def platform() -> Iterator[tuple[Endpoints, Geometry]]:
    """A simulator with a random true geometry, and that truth (for evaluation only)."""
    with Simulator(SimConfig(transport="virtual", channel="campaign-test", seed=11,
                             plant=PlantConfig(cmm_time_s=0.1))) as sim:
        yield Endpoints.from_json(sim.endpoints()), sim.true_geometry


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
    report = run_session(endpoints, NOMINAL, campaign_poses(), list(range(12)), log, campaign=CAMPAIGN,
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
        report = run_session(endpoints, NOMINAL, campaign_poses()[:6], list(range(6)), tmp_path / "run.mcap", campaign=quick,
                             controller_config=CONFIG, progress=False,
                             on_sample=lambda *_: sim.cmm_fault(delay_s=30.0))  # silent after the first sample
        with pytest.raises(CampaignError, match="the CMM could not register its frame"):
            run_session(endpoints, NOMINAL, campaign_poses()[:6], list(range(6)), tmp_path / "again.mcap", campaign=quick,
                        controller_config=CONFIG, progress=False)
    assert report.result.taken == [0] and list(report.result.skipped) == [1]
    assert "the CMM is unavailable" in report.result.interrupted
    events = [m.payload["message"] for m in fmt.read_log(tmp_path / "run.mcap").topic(fmt.TOPIC_EVENTS)]
    assert any("campaign stopped at pose 1" in e for e in events)


def test_the_log_opens_in_mcap_and_its_poses_follow_the_foxglove_schema(tmp_path: Path) -> None:
    with Simulator(SimConfig(transport="virtual", channel="schema-test", seed=3,
                             plant=PlantConfig(cmm_time_s=0.05))) as sim:
        run_session(Endpoints.from_json(sim.endpoints()), NOMINAL, campaign_poses()[:2], [0, 1], tmp_path / "run.mcap",
                    campaign=CAMPAIGN, controller_config=CONFIG, progress=False)
    with open(tmp_path / "run.mcap", "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        counts: dict[str, int] = {}
        validators: dict[str, Any] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            if schema.name.startswith("foxglove."):
                if schema.name not in validators:  # one validator per schema (jsonschema.validate builds one a call)
                    validators[schema.name] = jsonschema.validators.validator_for(schemas[schema.name])(
                        schemas[schema.name])
                validators[schema.name].validate(json.loads(message.data))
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


class StallingCycle:
    """The controller's cycle, with one pause of the loop thread on demand: a host stall, made on purpose."""

    def __init__(self, core: CycleController) -> None:
        self.core = core
        self.pause_s = 0.0

    def update(self, now_ns: int, late_ns: int = 0) -> None:
        """The cycle; first the pause, if one was asked for (the next cycle then starts that much late)."""
        if self.pause_s:
            pause, self.pause_s = self.pause_s, 0.0
            time.sleep(pause)
        self.core.update(now_ns, late_ns)

    def cycle_done(self, *args: Any) -> None:
        """As the controller's."""
        self.core.cycle_done(*args)


class StallDuringMeasurement:
    """A CMM whose `stall_at`-th measurement (1-based) pauses the loop as it starts."""

    def __init__(self, cmm: Any, cycle: StallingCycle, stall_at: int) -> None:
        self.cmm, self.cycle, self.stall_at, self.calls = cmm, cycle, stall_at, 0

    def measure(self) -> CMMMeasurement:
        """The real measurement, with the loop paused for 60 ms at its start on the chosen call."""
        self.calls += 1
        if self.calls == self.stall_at:
            self.cycle.pause_s = 0.06
        result: CMMMeasurement = self.cmm.measure()
        return result

    def __getattr__(self, name: str) -> Any:
        return getattr(self.cmm, name)


def test_a_loop_stall_during_a_measurement_is_ridden_through_and_the_pose_measured_again(tmp_path: Path) -> None:
    with Simulator(SimConfig(transport="virtual", channel="stall-test", seed=6,
                             plant=PlantConfig(cmm_time_s=0.1))) as sim, \
            open_hardware(Endpoints.from_json(sim.endpoints())) as (_bus, legs, cmm), \
            LogWriter(tmp_path / "run.mcap") as log:
        controller = Controller(legs, NOMINAL, log, CONFIG)
        cycle = StallingCycle(controller.core)
        controller.loop.cycle = cycle
        with controller:
            controller.enable()
            registration = register_cmm(cmm, NOMINAL, CAMPAIGN, log)
            stalling = StallDuringMeasurement(cmm, cycle, stall_at=2)  # the first measurement of pose 1
            result = run_campaign(controller, stalling, registration, campaign_poses()[:3], [0, 1, 2], log, CAMPAIGN)  # type: ignore[arg-type]
            assert controller.state == State.HOLDING and controller.stalls >= 1
    assert result.taken == [0, 1, 2] and not result.interrupted and not result.skipped
    assert result.repeated >= 1 and stalling.calls == 3 + result.repeated  # pose 1 measured again, at least
    events = [m.payload["message"] for m in fmt.read_log(tmp_path / "run.mcap").topic(fmt.TOPIC_EVENTS)]
    assert any("a host stall fell into its settle or measurement; settling and measuring it again" in e
               for e in events)
    assert any(e.startswith("host stall ridden through: ") for e in events), events


def test_a_cmm_quicker_than_the_average_still_gets_its_readings_averaged(tmp_path: Path) -> None:
    # found with tests/outside_rig, whose I++ CMM measures four balls in ~25 ms (10 cycles at 400 Hz): the sample
    # waited for no more readings than came during the measurement and stopped the campaign, blaming the encoders
    with Simulator(SimConfig(transport="virtual", channel="instant-cmm", seed=6,
                             plant=PlantConfig(cmm_time_s=0.0))) as sim:
        report = run_session(Endpoints.from_json(sim.endpoints()), NOMINAL, campaign_poses()[:2], [0, 1], tmp_path / "run.mcap",
                             campaign=CAMPAIGN, controller_config=CONFIG, progress=False)
    assert report.result.taken == [0, 1] and not report.result.interrupted, report.result.interrupted
