"""PDO layouts from device files: generated codecs, freshness per layout, and the start-up check that refuses a
wrong device file with one line per object (node, index:subindex, expected, found)."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.canopen import LegNetwork
from drivers.canopen import protocol as cp
from drivers.canopen.pdo_layout import DeviceFileError, encoder_codec, load_device
from drivers.canopen.rig import RigFileError, default_rig, load_rig
from drivers.canopen.startup import StartupCheckError
from drivers.errors import StaleReadingError
from hil.session import Endpoints, open_hardware
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import REPO_ROOT

CONFIGS = REPO_ROOT / "configs"
LAYOUTS = {"ours": CONFIGS / "rig-ours.toml", "linear": CONFIGS / "rig-cia406-linear.toml",
           "rotary": CONFIGS / "rig-cia406-rotary.toml"}


@given(st.floats(-1000.0, 5000.0, allow_nan=False), st.integers(0, 255))
def test_our_generated_codec_is_the_thin_codec(mm: float, status: int) -> None:
    codec = default_rig().codecs[0]
    assert codec.encode(mm, status) == cp.encode_encoder_tpdo(mm, status)
    assert codec.decode(cp.encode_encoder_tpdo(mm, status))[:2] == cp.decode_encoder_tpdo(cp.encode_encoder_tpdo(mm, status))


def test_the_three_layouts_come_from_their_device_files() -> None:
    ours, linear, rotary = (load_rig(LAYOUTS[k]) for k in ("ours", "linear", "rotary"))
    assert [c.tpdo.struct_format() for c in (ours.codecs[0], linear.codecs[0], rotary.codecs[0])] == \
        ["<iB", "<Ih", "<I"]
    assert ours.codecs[0].has_counter and not linear.codecs[0].has_counter and not rotary.codecs[0].has_counter
    assert linear.codecs[0].mm_per_count == pytest.approx(0.001)  # 0x6005:1 = 1000 nm
    assert linear.codecs[0].mm_s_per_count == pytest.approx(0.1)  # 0x6005:2 = 100 µm/s
    assert rotary.codecs[0].mm_per_count == pytest.approx(1e-4)  # from the rig file: no 0x6005 in a rotary
    assert linear.codecs[0].tpdo.transmission_type == 254 and linear.encoders[0].event_timer_ms == 2
    assert rotary.codecs[0].tpdo.mapping == (0x60040020,)
    assert linear.codecs[0].decode(linear.codecs[0].encode(612.345, 0, -12.3)) == pytest.approx((612.345, 0, -12.3))
    assert [n.codec.tpdo.cob_id for n in linear.encoders if n.codec] == [0x181, 0x182, 0x183, 0x184, 0x185, 0x186]


def test_unusable_device_and_rig_files_say_what_to_fix(tmp_path: Path) -> None:
    device = load_device(CONFIGS / "cia406-rotary.eds", 1)
    with pytest.raises(DeviceFileError, match=r"no TPDO maps 0x6020:1"):
        encoder_codec(device, (0x6020, 1))
    with pytest.raises(DeviceFileError, match=r"no position step 0x6005:1; give mm_per_count"):
        encoder_codec(device, (0x6004, 0))
    bad = tmp_path / "rig.toml"
    bad.write_text(LAYOUTS["ours"].read_text().replace("drive_node = 0x16", "drive_node = 0x15"))
    with pytest.raises(RigFileError, match="must be distinct"):
        load_rig(bad)
    bad.write_text(LAYOUTS["ours"].read_text().replace('"leg_encoder.eds"', '"nowhere.eds"'))
    with pytest.raises(RigFileError, match=r"'nowhere\.eds' not found"):
        load_rig(bad)
    bad.write_text(LAYOUTS["ours"].read_text().replace('"leg_drive.eds"', '"leg_encoder.eds"'))
    with pytest.raises(RigFileError, match=r"leg_encoder\.eds: no control word 0x6040:0; a CiA 408 drive needs"):
        load_rig(bad)
    bad.write_text('[rig]\nname = "x"\n')
    with pytest.raises(RigFileError, match="needs 6"):
        load_rig(bad)


def test_other_node_ids_keep_the_layout_on_their_own_tpdos() -> None:
    with can.Bus(interface="virtual", channel="devices-ids") as bus:
        net = LegNetwork(bus, encoder_ids=(0x21, 0x22, 0x23, 0x24, 0x25, 0x26), use_canopen_nodes=False)
        for leg in range(cp.LEGS):
            net.notify(0x1A1 + leg, cp.encode_encoder_tpdo(10.0 + leg, 1), 0.0)
        np.testing.assert_allclose(net.latest_readings().readings_mm, 10.0 + np.arange(6))


@pytest.fixture
def unit_net(request: pytest.FixtureRequest) -> Iterator[LegNetwork]:
    with can.Bus(interface="virtual", channel="devices-unit") as bus:
        yield LegNetwork(bus, use_canopen_nodes=False, rig=load_rig(LAYOUTS[request.param]))


@pytest.mark.parametrize("unit_net", ["rotary"], indirect=True)
def test_without_a_counter_a_reading_is_fresh_when_it_arrives_after_the_sync(unit_net: LegNetwork) -> None:
    codec = unit_net.rig.codecs[0]
    for leg in range(cp.LEGS):
        unit_net.notify(0x181 + leg, codec.encode(600.0 + leg), 0.0)
    t = time.monotonic_ns()
    with pytest.raises(StaleReadingError):
        unit_net.wait_fresh(t, 0.0)  # nothing arrived after this SYNC yet
    for leg in range(cp.LEGS):
        unit_net.notify(0x181 + leg, codec.encode(600.0 + leg), 0.0)  # the same value again: still fresh, at rest
    np.testing.assert_allclose(unit_net.wait_fresh(t, 0.0).readings_mm, 600.0 + np.arange(6))


@pytest.mark.parametrize("unit_net", ["rotary"], indirect=True)
def test_a_reading_unchanged_while_the_set_point_moves_is_a_frozen_chain(unit_net: LegNetwork) -> None:
    codec = unit_net.rig.codecs[0]
    base = 600.0 + np.arange(6)
    unit_net.send_setpoints(base)
    for step in range(1, 8):  # the set-points move 0.1 mm per cycle; leg 2's reading never changes
        unit_net.send_setpoints(base + 0.1 * step)
        t = time.monotonic_ns()
        for leg in range(cp.LEGS):
            unit_net.notify(0x181 + leg, codec.encode(base[leg] + (0.0 if leg == 1 else 0.1 * step)), 0.0)
        if step <= 6:  # up to 0.5 mm of travel since its first frame is still plausible
            unit_net.wait_fresh(t, 0.0)
    with pytest.raises(StaleReadingError, match=r"leg 2: frames arrive but the reading stays unchanged while the "
                                                r"set-point moved 0\.60 mm") as err:
        unit_net.wait_fresh(t, 0.0)
    assert err.value.legs == (2,)


@pytest.mark.parametrize("unit_net", ["linear"], indirect=True)
def test_asynchronous_readings_are_fresh_for_their_event_timer_and_speed_must_agree(unit_net: LegNetwork) -> None:
    codec = unit_net.rig.codecs[0]
    for leg in range(cp.LEGS):
        unit_net.notify(0x181 + leg, codec.encode(600.0, 0, 0.0), 0.0)
    # times from the readings' own reception stamps, so that a pause of this process cannot move them
    received = unit_net.latest_readings().timestamps_ns
    unit_net.wait_fresh(int(received.max()) + 1_000_000, 0.0)  # 2 ms event timer: 1 ms before the SYNC is fresh
    with pytest.raises(StaleReadingError):
        unit_net.wait_fresh(int(received.min()) + 3_000_000, 0.0)  # 3 ms before it is not
    while time.monotonic_ns() < received.max() + 3_000_000:  # until those readings are past their timer
        time.sleep(0.001)
    unit_net.notify(0x183, codec.encode(600.0, 0, 40.0), 0.0)  # same position, speed 40 mm/s: implausible
    for leg in (0, 1, 3, 4, 5):
        unit_net.notify(0x181 + leg, codec.encode(600.001, 0, 0.0), 0.0)
    others = unit_net.latest_readings().timestamps_ns[[0, 1, 3, 4, 5]]
    with pytest.raises(StaleReadingError, match="its speed says the leg moves") as err:
        unit_net.wait_fresh(int(others.min()), 0.0)
    assert err.value.legs == (3,)


@pytest.mark.parametrize("unit_net", ["linear"], indirect=True)
def test_a_frame_of_another_layout_is_refused_naming_the_mapping(unit_net: LegNetwork) -> None:
    unit_net.notify(0x181, cp.encode_encoder_tpdo(600.0, 1), 0.0)  # our 5-byte frame where 6 bytes are mapped
    assert "TPDO1 has 6" in unit_net.health().last_error


def _edited(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """A copy of a shipped rig whose encoder device file has `old` replaced by `new`."""
    eds = tmp_path / f"wrong-{name}.eds"
    text = (CONFIGS / "cia406-linear.eds").read_text()
    assert old in text, old
    eds.write_text(text.replace(old, new))
    rig = tmp_path / f"rig-{name}.toml"
    rig.write_text(LAYOUTS["linear"].read_text().replace('"cia406-linear.eds"', f'"{eds.name}"'))
    return rig


WRONG = {  # what is off -> (text in the device file, its replacement, expected line per encoder)
    "mapping": ("[1A00sub0]\nParameterName=Highest sub-index supported\nObjectType=0x7\nDataType=0x0005\n"
                "AccessType=ro\nDefaultValue=2", "[1A00sub0]\nParameterName=Highest sub-index supported\n"
                "ObjectType=0x7\nDataType=0x0005\nAccessType=rw\nDefaultValue=1",
                r"0x1A00:0 number of mapped objects: expected 1, found 2"),
    "scaling": ("Position step setting (nm)\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\nDefaultValue=1000",
                "Position step setting (nm)\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\nDefaultValue=100",
                r"0x6005:1 position step \(nm\): expected 100, found 1000"),
    "device type": ("DefaultValue=0x00080196", "DefaultValue=0x00020196",
                    r"0x1000:0 device type: expected 0x00020196, found 0x00080196"),
}


@pytest.fixture(scope="module")
def linear_sim() -> Iterator[Simulator]:
    with Simulator(SimConfig(transport="virtual", channel="devices-check", seed=2,
                             rig_path=str(LAYOUTS["linear"]))) as sim:
        yield sim


def _check(rig_path: Path, sim: Simulator) -> LegNetwork:
    with can.Bus(interface="virtual", channel="devices-check") as bus, LegNetwork(bus, rig=load_rig(rig_path)) as net:
        net.reset_nodes()
        net.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, 2.0)
        net.check_devices()
        return net


@pytest.mark.parametrize("what", list(WRONG))
def test_a_wrong_device_file_is_refused_at_start_up_one_line_per_object(
        what: str, tmp_path: Path, linear_sim: Simulator) -> None:
    old, new, line = WRONG[what]
    with pytest.raises(StartupCheckError) as err:
        _check(_edited(tmp_path, what.replace(" ", "-"), old, new), linear_sim)
    lines = err.value.lines
    assert len(lines) == cp.LEGS, lines  # one object off on each of the six encoders, nothing else
    for node, text in zip(range(1, 7), lines, strict=True):
        assert re.match(rf"node 0x0{node} \(leg {node} encoder, wrong-[a-z-]+\.eds\) {line}$", text), text
    assert str(err.value).count("\n") == cp.LEGS  # the summary, then one line per object


def test_the_right_files_pass_and_the_rig_files_identity_is_checked(tmp_path: Path, linear_sim: Simulator) -> None:
    _check(LAYOUTS["linear"], linear_sim)  # also writes event timer 2 ms (the device ships with 1 ms)
    rig = tmp_path / "rig.toml"
    rig.write_text(LAYOUTS["linear"].read_text().replace("product_code = 0x406", "product_code = 0x999")
                   .replace('"cia406-linear.eds"', f'"{CONFIGS / "cia406-linear.eds"}"'))
    with pytest.raises(StartupCheckError, match=r"node 0x01 .* 0x1018:2 product code: expected 0x00000999, found 0x00000406"):
        _check(rig, linear_sim)


def test_stewart_sim_impersonates_a_rig_and_refuses_a_device_file_it_cannot_scale() -> None:
    def sim(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "hil.cli", "sim", "--transport", "virtual", "--duration", "0",
                               *args], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)

    assert sim("--rig", str(LAYOUTS["linear"])).returncode == 0
    refused = sim("--devices", str(CONFIGS / "cia406-rotary.eds"))
    assert refused.returncode == 2 and "no position step 0x6005:1; give mm_per_count" in refused.stderr


LAYOUT_SETPOINTS_MM = (np.array([540.0, 555.0, 570.0, 585.0, 600.0, 615.0]),  # a different length per leg
                       np.array([610.0, 520.0, 600.0, 530.0, 590.0, 540.0]))  # and a second, to show the scale
RAMP_CYCLES = 200  # SYNCs from one set of lengths to the next (~0.5 s)


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_each_layout_reads_the_true_legs_after_the_hosts_start_up(layout: str) -> None:
    """What a campaign needs of a layout: after the host's start-up (SDO checks and configuration), the readings
    decoded from its TPDOs are the legs' true readings, leg by leg, at two sets of lengths (offset and scale),
    to within a count and the encoders' noise. A 12-pose campaign on one layout (`tests/drivers/
    test_devices_campaign.py`) shows the rest: such readings calibrate to the truth."""
    path = str(LAYOUTS[layout])
    rig = load_rig(path)
    tolerance = np.array([c.mm_per_count for c in rig.codecs]) + 5 * 0.0005  # a count, 5 sigma of the noise
    with Simulator(SimConfig(transport="virtual", channel=f"layout-{layout}", seed=3, rig_path=path)) as sim:
        endpoints = dataclasses.replace(Endpoints.from_json(sim.endpoints()), rig=path)
        with open_hardware(endpoints) as (_bus, legs, _cmm):
            legs.sync_and_wait(0.5)
            legs.enable()
            for setpoints in LAYOUT_SETPOINTS_MM:
                start = legs.sync_and_wait(0.5).readings_mm
                for k in range(1, RAMP_CYCLES + 1):  # smooth, as the loop's moves: a jump, or a set-point that runs
                    ramp = (1 - np.cos(np.pi * k / RAMP_CYCLES)) / 2  # ahead of legs at rest, is what the freshness
                    legs.send_setpoints(start + (setpoints - start) * ramp)  # check calls a frozen measuring chain
                    legs.sync_and_wait(0.5)
                deadline = time.monotonic() + 5.0
                arrived = False  # the drives took the host's set-points, and the legs are at rest there
                while not arrived and time.monotonic() < deadline:  # set-points come every cycle, as the loop's
                    legs.send_setpoints(setpoints)
                    legs.sync_and_wait(0.5)
                    arrived = sim.plant.settled() and np.allclose(sim.plant.true_readings(), setpoints, atol=1e-6)
                    time.sleep(0.002)
                assert arrived, (layout, sim.plant.true_readings(), setpoints)
                true = sim.plant.true_readings()
                readings = legs.sync_and_wait(0.5).readings_mm
                assert np.all(np.abs(readings - true) <= tolerance), (layout, readings - true)
            legs.disable()
