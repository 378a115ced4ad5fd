"""CiA 408 drives through the host's start-up: a vendor-style drive (fixed mapping, dummy entries, silent TPDO,
local mode) configured and driven, what bad input gets, dummy entries on both sides, the rig's defaults."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.canopen import LegNetwork
from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from drivers.canopen.rig import RigFileError, load_rig
from drivers.canopen.startup import StartupCheckError
from drivers.errors import NodeStateError
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import REPO_ROOT

S = c408.DeviceState
CONFIGS = REPO_ROOT / "configs"
VENDOR_RIG = CONFIGS / "rig-cia408.toml"
LIVE_S = 5.0  # a liveness bound for waits that must succeed, not a timing figure
CHANNEL = "cia408-startup"


@pytest.fixture(scope="module")
def vendor_sim() -> Iterator[Simulator]:
    with Simulator(SimConfig(transport="virtual", channel=CHANNEL, seed=5, rig_path=str(VENDOR_RIG))) as sim:
        yield sim


# --- a vendor-style drive through the host's start-up ---------------------------------------------------------


def _started(vendor_sim: Simulator, rig_path: Path = VENDOR_RIG) -> tuple[can.BusABC, LegNetwork]:
    bus = can.Bus(interface="virtual", channel=CHANNEL)
    net = LegNetwork(bus, rig=load_rig(rig_path)).start()
    net.reset_nodes()
    net.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, LIVE_S)
    return bus, net


def test_the_host_configures_a_vendor_drive_and_drives_it_through_its_fixed_mapping(vendor_sim: Simulator) -> None:
    bus, net = _started(vendor_sim)
    sent: list[tuple[int, bytes]] = []
    net.add_frame_tap(lambda direction, can_id, data, _ns: sent.append((can_id, data)) if direction == "tx" else None)
    try:
        strokes = [(0.0, 700.0)] * cp.LEGS
        net.check_devices(strokes)
        # the SDO writes of the start-up on the wire (expedited downloads to 0x600 + id): index LE at bytes 1-2
        written = {(can_id - 0x600, int.from_bytes(d[1:3], "little"), d[3]) for can_id, d in sent
                   if 0x600 < can_id < 0x680 and d[0] & 0xE0 == 0x20}
        for nid in cp.DRIVE_NODE_IDS:
            assert {(nid, 0x6042, 0), (nid, 0x6043, 0), (nid, 0x1800, 2), (nid, 0x1017, 0), (nid, 0x1029, 1),
                    (nid, 0x6620, 1), (nid, 0x6621, 1)} <= written
        assert net.sdo_read(0x14, 0x6042) == b"\x01" and net.sdo_read(0x14, 0x6043) == b"\x09"
        assert net.sdo_read(0x14, 0x1800, 2) == bytes([10])
        assert struct.unpack("<i", net.sdo_read(0x14, 0x6620, 1))[0] == 700_000  # µm
        net.start_nodes()
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        start = net.sync_and_wait(LIVE_S).readings_mm
        net.enable()
        sent.clear()
        target = start + 5.0
        deadline = time.monotonic() + LIVE_S
        while time.monotonic() < deadline:
            net.sync_and_wait(LIVE_S)
            net.send_setpoints(target)
            time.sleep(0.002)
            if np.abs(net.latest_readings().readings_mm - target).max() < 0.01:
                break
        np.testing.assert_allclose(net.latest_readings().readings_mm, target, atol=0.01)
        # its RPDO, by hand: dummy INT16 (any), control word 0x000F, 0x6600:1 INT32 in µm
        rpdos = {can_id: d for can_id, d in sent if 0x211 <= can_id <= 0x216}
        assert len(rpdos) == 6 and all(len(d) == 8 and d[2:4] == b"\x0f\x00" for d in rpdos.values())
        assert [struct.unpack("<i", rpdos[0x211 + i][4:8])[0] for i in range(6)] == \
            [round(v * 1000) for v in target]
        assert net.drive_states() == [S.ACTIVE] * cp.LEGS  # its status TPDO (a dummy byte at its end)
        net.hold()
        net.set_drive_state(S.HOLD)  # checked by SDO
        net.set_drive_state(S.DISABLED)
    finally:
        net.close()
        bus.shutdown()


def test_bad_drive_input_gets_one_line_that_names_the_object(vendor_sim: Simulator, tmp_path: Path) -> None:
    text = VENDOR_RIG.read_text().replace('device = "cia408-axis.eds"', f'device = "{CONFIGS / "cia408-axis.eds"}"')
    rig = tmp_path / "rig.toml"
    rig.write_text(text.replace("product_code = 0x00408A01", "product_code = 0x00408A02"))
    bus, net = _started(vendor_sim, rig)
    try:
        with pytest.raises(StartupCheckError, match=r"0x1018:2 product code: expected 0x00408A02, found "
                                                     r"0x00408A01"):
            net.check_devices()
    finally:
        net.close()
        bus.shutdown()
    bus, net = _started(vendor_sim)
    try:  # a stroke beyond the drive's range: the limit write is refused, the line says what the abort means
        with pytest.raises(StartupCheckError, match=r"node 0x11 \(leg 1 drive, cia408-axis\.eds\) 0x6620:1 \(upper "
                                                     r"position limit \(counts\)\): write of 1600000 refused: value "
                                                     r"of the parameter written too high\. Fix: "):
            net.check_devices([(0.0, 1600.0)] * cp.LEGS)
    finally:
        net.close()
        bus.shutdown()
    rig.write_text(text.replace("control_mode = 9", "control_mode = 12"))
    with pytest.raises(RigFileError, match="control_mode = 12 is not a CiA 408 control mode"):
        load_rig(rig)
    no_control = tmp_path / "no-control.eds"
    eds = (CONFIGS / "cia408-axis.eds").read_text()
    no_control.write_text(eds.replace("[6040]", "[2040]").replace("0x60400010", "0x20400010"))
    rig.write_text(text.replace(f'"{CONFIGS / "cia408-axis.eds"}"', f'"{no_control}"'))
    with pytest.raises(RigFileError, match=r"no control word 0x6040:0"):
        load_rig(rig)
    rig.write_text(text.replace('setpoint = "0x6600:1"', 'setpoint = "0x6614:1"'))  # not in its fixed RPDO
    bus, net = _started(vendor_sim, rig)
    try:
        with pytest.raises(StartupCheckError, match=r"maps no RPDO with 0x6040:0, 0x6614:1 and its RPDO1 mapping "
                                                     r"is fixed.*Fix: set rig.drive.setpoint"):
            net.check_devices()
    finally:
        net.close()
        bus.shutdown()


def test_a_drive_that_does_not_reach_active_names_the_leg_its_state_and_status_word(vendor_sim: Simulator) -> None:
    bus, net = _started(vendor_sim)
    try:
        net.check_devices()
        net.start_nodes()
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        net.sync_and_wait(LIVE_S)
        net.send_message(cp.NMT_ID, cp.encode_nmt(cp.NMTCommand.STOP, 0x13))  # leg 3 takes no PDO any more
        net.send_message(cp.NMT_ID, cp.encode_nmt(cp.NMTCommand.STOP, 0x13))
        time.sleep(0.05)
        with pytest.raises(NodeStateError, match=r"drive of leg 3 \(node 0x13\) did not reach DISABLED within "
                                                  r"0.2 s: it is in INIT, status word 0x0008\. Fix: "):
            net.set_drive_state(S.ACTIVE, 0.2)
    finally:
        net.close()
        bus.shutdown()


# --- dummy entries (CiA 301 objects 0x0001-0x0007) on both sides: a CiA 406 sensor whose TPDO starts with one ---


def _dummy_first_encoder(folder: Path) -> Path:
    """The shipped encoder's EDS with TPDO1 = dummy UNSIGNED8 (0x00050008), status byte, position: the position
    is the second value and the third mapped object."""
    eds = (REPO_ROOT / "drivers" / "canopen" / "eds" / "leg_encoder.eds").read_text()
    eds = eds.replace("Dummy0005=0", "Dummy0005=1")
    eds = eds.replace("[1A00]\nParameterName=TPDO1 mapping parameter\nObjectType=0x9\nSubNumber=3",
                      "[1A00]\nParameterName=TPDO1 mapping parameter\nObjectType=0x9\nSubNumber=4")
    eds = eds.replace("AccessType=ro\nDefaultValue=2\nPDOMapping=0\n\n[1A00sub1]",
                      "AccessType=rw\nDefaultValue=3\nPDOMapping=0\n\n[1A00sub1]")
    eds = eds.replace("DefaultValue=0x60040020\nPDOMapping=0\n\n[1A00sub2]",
                      "DefaultValue=0x00050008\nPDOMapping=0\n\n[1A00sub2]")
    eds = eds.replace("DefaultValue=0x21010008\nPDOMapping=0\n",
                      "DefaultValue=0x21010008\nPDOMapping=0\n\n[1A00sub3]\nParameterName=Mapped object 3\n"
                      "ObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=0x60040020\nPDOMapping=0\n", 1)
    path = folder / "dummy-first-encoder.eds"
    path.write_text(eds)
    return path


def test_a_sensor_whose_tpdo_starts_with_a_dummy_byte_is_read_right_after_the_start_up(tmp_path: Path) -> None:
    eds = _dummy_first_encoder(tmp_path)
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text((CONFIGS / "rig-ours.toml").read_text().replace('"leg_encoder.eds"', f'"{eds}"'))
    rig = load_rig(rig_path)
    codec = rig.codecs[0]
    assert codec.tpdo.mapping == (0x00050008, 0x21010008, 0x60040020) and codec.tpdo.struct_format() == "<1xBi"
    # the host's decoder, against a frame written by hand: pad byte, status byte, INT32 counts of 0.1 µm
    assert codec.decode(b"\xee\x03" + (6_123_450).to_bytes(4, "little"))[:2] == (pytest.approx(612.345), 3)
    with Simulator(SimConfig(transport="virtual", channel="dummy-first", seed=4, rig_path=str(rig_path))) as sim, \
            can.Bus(interface="virtual", channel="dummy-first") as bus, LegNetwork(bus, rig=rig) as net:
        net.reset_nodes()
        net.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, LIVE_S)
        net.check_devices()  # writes the (writable) mapping: the sim's TPDO is the written one
        net.start_nodes()
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        frames: list[bytes] = []
        net.subscribe(0x181, lambda can_id, data, _t: frames.append(bytes(data)))
        readings = net.sync_and_wait(LIVE_S).readings_mm
        np.testing.assert_allclose(readings, sim.true_readings(), atol=0.005)
        assert frames and len(frames[-1]) == 6
        by_hand = int.from_bytes(frames[-1][2:6], "little", signed=True) / 10_000  # after pad and status bytes
        assert by_hand == pytest.approx(readings[0], abs=1e-9)


def test_a_rig_without_a_drive_table_gets_the_shipped_drive_and_an_offset_shifts_the_axis(tmp_path: Path) -> None:
    legs = "".join(f"[[rig.leg]]\nencoder_node = {i}\ndrive_node = {0x10 + i}\n" for i in range(1, 7))
    bare = tmp_path / "bare.toml"
    bare.write_text('[rig]\nname = "defaults"\n' + legs)
    rig = load_rig(bare)
    assert {n.device.path.name for n in rig.drives} == {"leg_drive.eds"}
    assert {n.device.path.name for n in rig.encoders} == {"leg_encoder.eds"}
    shifted = tmp_path / "offset.toml"
    shifted.write_text('[rig]\n[rig.drive]\nposition_offset_mm = 12.5\n' + legs)
    codec = load_rig(shifted).drives[0].drive
    assert codec is not None
    # the drive's axis is 12.5 mm ahead of the sensor: a reading of 100 mm is 112 500 µm on the drive
    assert codec.encode(0x0F, 100.0) == [(0x211, struct.pack("<Hi", 0x0F, 112_500))]
    assert codec.decode(struct.pack("<Hi", 0x0F, 112_500)) == (0x0F, pytest.approx(100.0))


def test_a_drive_left_faulted_by_a_previous_masters_silence_is_reset_at_start_up(vendor_sim: Simulator) -> None:
    bus, net = _started(vendor_sim)
    try:
        net.check_devices()
        net.start_nodes()  # the reset goes in the RPDOs, as in hil.session
        net.wait_nmt_state(cp.NMTState.OPERATIONAL, LIVE_S)
        net.configure_drive_watchdog(50)
        net.start_heartbeat(0.01)
        time.sleep(0.05)
        net.stop_heartbeat()  # the previous master falls silent
        deadline = time.monotonic() + LIVE_S
        while net.sdo_read(0x16, 0x6041)[0] & 0x0F != 0b0001 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert net.sdo_read(0x16, 0x604E) == (0x8130).to_bytes(2, "little")  # heartbeat error, fail-safe
        assert net.reset_watchdog_faults() == [1, 2, 3, 4, 5, 6]
        assert [net.sdo_read(nid, 0x6041)[0] & 0x0F for nid in cp.DRIVE_NODE_IDS] == [0b1001] * 6  # DISABLED
        assert net.reset_watchdog_faults() == []
    finally:
        net.close()
        bus.shutdown()
