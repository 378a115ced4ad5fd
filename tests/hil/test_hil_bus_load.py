"""The measured bus load: the meter's frame tap counts each frame's worst-case bits on its bus, and a run logs
/can/bus_load once a second with the computed figure of `stewart rig check` and a measured one near it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from drivers.canopen import BusBudgetError
from drivers.canopen import protocol as cp
from hil.bus_load import BusLoadMeter, checked_loads, planned_loads
from hil.campaign import CampaignConfig
from hil.demo import calibration_poses
from hil.log import format as fmt
from hil.run import run_session
from hil.session import Endpoints
from kinematics import load_geometry
from sim_backend.plant import PlantConfig
from sim_backend.simulator import SimConfig, Simulator
from tests.drivers.rig_files import THREE_BUSES, TWO_BUSES, write_rig
from tests.helpers import DEFAULT_GEOMETRY, wait_for

SCHEMA = jsonschema.validators.validator_for(fmt.SCHEMAS["stewart.BusLoad"])(fmt.SCHEMAS["stewart.BusLoad"])


class ListLog:
    """A log that keeps what it is given."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, Any]] = []

    def log(self, topic: str, payload: Any, log_time_ns: int | None = None) -> bool:
        self.messages.append((topic, payload))
        return True


def test_each_frame_counts_on_its_nodes_bus_and_broadcasts_on_every_bus(tmp_path: Path) -> None:
    rig, loads = planned_loads(write_rig(tmp_path, "two.toml", TWO_BUSES), 400.0)
    meter = BusLoadMeter(loads, rig)
    frames = [("tx", 0x080, b""), ("rx", 0x181, bytes(5)), ("tx", 0x214, bytes(6)), ("rx", 0x704, b"\x05"),
              ("rx", 0x584, bytes(8)), ("tx", 0x000, b"\x01\x00"), ("rx", 0x7E5, bytes(8)), ("tx", 0x77F, b"\x05")]
    for direction, can_id, data in frames:
        meter.frame(direction, can_id, data, 0)
    both = cp.frame_bits(0) + cp.frame_bits(2) + cp.frame_bits(8) + cp.frame_bits(1)  # SYNC, NMT, foreign, 0x77F
    assert meter.bits() == [both + cp.frame_bits(5), both + cp.frame_bits(6) + cp.frame_bits(1) + cp.frame_bits(8)]
    # one transport per bus: its tap counts what it carries on its own bus only
    before = meter.bits()
    meter.tap_for("b")("tx", 0x080, b"", 0)
    meter.tap_for("b")("rx", 0x181, bytes(5), 0)
    assert meter.bits() == [before[0], before[1] + cp.frame_bits(0) + cp.frame_bits(5)]


def test_the_meter_logs_the_schema_once_a_period(tmp_path: Path) -> None:
    rig, loads = planned_loads(write_rig(tmp_path, "two.toml", TWO_BUSES), 400.0)
    log = ListLog()
    with BusLoadMeter(loads, rig, log, period_s=0.01) as meter:
        meter.frame("tx", 0x080, b"", 0)
        assert wait_for(lambda: meter.published >= 3, 5.0)
    topics = {topic for topic, _ in log.messages}
    assert topics == {fmt.TOPIC_BUS_LOAD} and fmt.TOPIC_SCHEMAS[fmt.TOPIC_BUS_LOAD] == "stewart.BusLoad"
    for _, payload in log.messages:
        SCHEMA.validate(payload)
        assert [(b["bus"], b["computed_pct"]) for b in payload["buses"]] == [(b.bus, round(b.percent, 2))
                                                                             for b in loads]
    # per bus: 400 x (SYNC 55 + 3 x 105 + 3 x 115) + 40 x 3 x 115 + 7 heartbeats x 10 x 65 = 304 350 bit/s
    assert "bus a 30.4 % computed" in meter.summary() and "bus b 30.4 % computed" in meter.summary()


def test_a_run_logs_the_computed_and_the_measured_load_of_its_bus(tmp_path: Path) -> None:
    nominal = load_geometry(DEFAULT_GEOMETRY)
    poses = calibration_poses(nominal, 12, seed=4)[:3]
    with Simulator(SimConfig(transport="virtual", channel="bus-load-test", seed=3,
                             plant=PlantConfig(cmm_time_s=0.05))) as sim:
        report = run_session(Endpoints.from_json(sim.endpoints()), nominal, poses, [0, 1, 2], tmp_path / "run.mcap",
                             campaign=CampaignConfig(), progress=False)
    _, (computed,) = planned_loads(None, 400.0)  # what `stewart rig check` says of our own legs at 400 Hz
    assert computed.percent == pytest.approx(58.605)  # by hand: tests/drivers/test_drivers_bus_load.py
    messages = fmt.read_log(tmp_path / "run.mcap", [fmt.TOPIC_BUS_LOAD]).topic(fmt.TOPIC_BUS_LOAD)
    assert len(messages) >= 2
    for message in messages:
        SCHEMA.validate(message.payload)
        (bus,) = message.payload["buses"]
        assert bus["bus"] == "a" and bus["computed_pct"] == round(computed.percent, 2)
    measured = np.array([m.payload["buses"][0]["measured_pct"] for m in messages])
    # every SYNC answered and every set-point sent: the count; the loop's missed deadlines only take from it
    assert measured.max() <= 1.05 * computed.percent and measured.max() >= 0.5 * computed.percent
    assert report.bus_load.startswith(f"bus load (worst-case stuffing): bus a {computed.percent:.1f} % computed, ")



def test_buses_that_share_one_channel_are_checked_as_the_one_bus_they_are(tmp_path: Path) -> None:
    three = write_rig(tmp_path, "three.toml", THREE_BUSES)
    _, loads = checked_loads(three, 1000.0, 70.0, channels=3)  # 52.1 % each on its own channel
    assert [round(b.percent, 1) for b in loads] == [52.1] * 3
    with pytest.raises(BusBudgetError, match=r"the rig's buses a, b, c share this run's 1 CAN channel: 145\.2 % "
                                             r"loaded at 1000 Hz .* Fix: a lower rate \(--rate 478 or less\)"):
        checked_loads(three, 1000.0, 70.0)
    checked_loads(three, 400.0, 70.0)  # 58.6 % on the one channel
