"""The leg CAN protocol: codecs round-trip, bad frames are refused, the bus load fits, the EDS files agree."""

from __future__ import annotations

from typing import Any

import canopen
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.canopen import protocol as cp

positions = st.floats(min_value=-1000.0, max_value=5000.0, allow_nan=False)


@given(positions, st.integers(0, 255))
def test_encoder_tpdo_round_trips_to_the_resolution(mm: float, status: int) -> None:
    data = cp.encode_encoder_tpdo(mm, status)
    assert len(data) == 5
    back, st_back = cp.decode_encoder_tpdo(data)
    assert abs(back - mm) <= cp.RESOLUTION_MM / 2 + 1e-12
    assert st_back == status


@given(positions, st.integers(0, 0xFFFF))
def test_setpoint_control_and_status_round_trip(mm: float, word: int) -> None:
    assert abs(cp.decode_setpoint(cp.encode_setpoint(mm)) - mm) <= cp.RESOLUTION_MM / 2 + 1e-12
    assert cp.decode_control(cp.encode_control(word)) == word
    w, actual = cp.decode_drive_status(cp.encode_drive_status(word, mm))
    assert w == word and abs(actual - mm) <= cp.RESOLUTION_MM / 2 + 1e-12


def test_wrong_lengths_and_out_of_range_values_are_refused() -> None:
    with pytest.raises(cp.FrameError, match="5 data bytes"):
        cp.decode_encoder_tpdo(b"\x00" * 4)
    with pytest.raises(cp.FrameError, match="4 data bytes"):
        cp.decode_setpoint(b"\x00" * 8)
    with pytest.raises(cp.FrameError, match="8 data bytes"):
        cp.decode_emcy(b"\x00")
    with pytest.raises(cp.FrameError, match="INTEGER32"):
        cp.encode_setpoint(1e6)
    emcy = cp.Emcy(0x8611, 0x21, b"abc")
    assert cp.decode_emcy(cp.encode_emcy(emcy)) == cp.Emcy(0x8611, 0x21, b"abc\x00\x00")


def test_resolution_and_bus_load_meet_the_budget() -> None:
    assert cp.RESOLUTION_MM <= 0.001
    assert cp.frame_bits(8) == 135 and cp.frame_bits(8, worst_case_stuffing=False) == 111
    assert cp.bus_load() < 0.70  # 500 Hz, 1 Mbit/s, worst-case stuffing, heartbeats included
    assert cp.bus_load(worst_case_stuffing=False) < cp.bus_load()
    assert cp.bus_load(drive_status_every=1) > 0.70  # why the drive status is not sent every cycle


def test_node_ids_and_cob_ids_do_not_collide() -> None:
    ids = cp.all_node_ids()
    assert len(set(ids)) == 12 and all(1 <= i <= 127 for i in ids)
    cob = {cp.SYNC_ID, cp.NMT_ID}
    for nid in ids:
        for base in (cp.EMCY_BASE, cp.TPDO1_BASE, cp.RPDO1_BASE, cp.RPDO2_BASE, cp.SDO_TX_BASE, cp.SDO_RX_BASE,
                     cp.HEARTBEAT_BASE):
            assert base + nid not in cob
            cob.add(base + nid)
    assert max(cp.encoder_tpdo_id(i) for i in range(6)) < min(cp.drive_status_id(i) for i in range(6))


@pytest.mark.parametrize(("device", "node_id"), [("encoder", 3), ("drive", 0x13)])
def test_eds_files_load_and_match_the_codecs(device: str, node_id: int) -> None:
    od: Any = canopen.import_od(str(cp.eds_path(device)), node_id=node_id)  # entries are records or variables
    assert od[cp.OD_HEARTBEAT_TIME].default == cp.HEARTBEAT_MS
    assert od[0x1800][1].default == cp.TPDO1_BASE + node_id
    mapped = [od[0x1A00][k].default for k in (1, 2)]
    if device == "encoder":
        assert mapped == [(cp.OD_POSITION_VALUE << 16) | 32, (cp.OD_ENCODER_STATUS << 16) | 8]
        assert od[0x1800][2].default == 1  # on every SYNC
        assert od[cp.OD_MEASURING_STEP][1].default == round(cp.RESOLUTION_MM * 1e6)  # nm
    else:
        assert mapped == [(cp.OD_STATUS_WORD << 16) | 16, (cp.OD_ACTUAL_VALUE << 16) | 32]
        assert od[0x1800][2].default == cp.DRIVE_STATUS_EVERY
        assert od[0x1400][1].default == cp.RPDO1_BASE + node_id
        assert od[0x1600][1].default == (cp.OD_SETPOINT << 16) | 32
        assert od[0x1601][1].default == (cp.OD_CONTROL_WORD << 16) | 16
    with pytest.raises(ValueError, match="encoder"):
        cp.eds_path("valve")
