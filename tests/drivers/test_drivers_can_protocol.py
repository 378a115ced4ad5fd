"""The leg CAN protocol: codecs round-trip, bad frames are refused, the bus load fits, the EDS files agree."""

from __future__ import annotations

from typing import Any

import canopen
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.canopen import protocol as cp
from drivers.canopen.rig import default_rig

positions = st.floats(min_value=-1000.0, max_value=5000.0, allow_nan=False)


@given(positions, st.integers(0, 255))
def test_encoder_tpdo_round_trips_to_the_resolution(mm: float, status: int) -> None:
    data = cp.encode_encoder_tpdo(mm, status)
    assert len(data) == 5
    back, st_back = cp.decode_encoder_tpdo(data)
    assert abs(back - mm) <= cp.RESOLUTION_MM / 2 + 1e-12
    assert st_back == status


@given(positions, st.integers(0, 0xFFFF))
def test_drive_rpdo_and_status_tpdo_bytes_are_the_cia408_layout(mm: float, word: int) -> None:
    codec = default_rig().drives[0].drive
    assert codec is not None
    counts = round(mm * 1000)  # 0x6600:2/3: metre, prefix -6: µm
    # by hand from the shipped EDS: RPDO1 0x211 = control word U16 LE, set-point INT32 LE
    assert codec.encode(word, mm) == [(0x211, word.to_bytes(2, "little") + counts.to_bytes(4, "little", signed=True))]
    status, actual = codec.decode(word.to_bytes(2, "little") + counts.to_bytes(4, "little", signed=True))
    assert status == word and actual == pytest.approx(counts / 1000, abs=1e-9)


def test_wrong_lengths_and_out_of_range_values_are_refused() -> None:
    with pytest.raises(cp.FrameError, match="5 data bytes"):
        cp.decode_encoder_tpdo(b"\x00" * 4)
    codec = default_rig().drives[0].drive
    assert codec is not None
    with pytest.raises(ValueError, match="6 data bytes, got 8"):
        codec.decode(b"\x00" * 8)
    with pytest.raises(cp.FrameError, match="8 data bytes"):
        cp.decode_emcy(b"\x00")
    with pytest.raises(cp.FrameError, match="INTEGER32"):
        cp.mm_to_counts(1e6)
    with pytest.raises(ValueError, match="does not fit 0x6600:1"):
        codec.encode(0x0F, 3e6)  # 3e9 µm
    emcy = cp.Emcy(0x8611, 0x21, b"abc")
    assert cp.decode_emcy(cp.encode_emcy(emcy)) == cp.Emcy(0x8611, 0x21, b"abc\x00\x00")


def test_resolution_and_bus_load_meet_the_budget() -> None:
    assert cp.RESOLUTION_MM <= 0.001
    assert cp.frame_bits(8) == 135 and cp.frame_bits(8, worst_case_stuffing=False) == 111
    # CiA 408 frames (control word + INT32 set-point in each RPDO): 500 Hz on one 1 Mbit/s bus is over the
    # 70 % budget with worst-case stuffing, 400 Hz within it (heartbeats included)
    assert cp.bus_load(400.0) < 0.70 < cp.bus_load(500.0)
    assert cp.bus_load(worst_case_stuffing=False) < cp.bus_load()
    assert cp.bus_load(400.0, drive_status_every=1) > 0.70  # why the drive status is not sent every cycle


def test_node_ids_and_cob_ids_do_not_collide() -> None:
    ids = cp.all_node_ids()
    assert len(set(ids)) == 12 and all(1 <= i <= 127 for i in ids)
    cob = {cp.SYNC_ID, cp.NMT_ID}
    for nid in ids:
        for base in (cp.EMCY_BASE, cp.TPDO1_BASE, cp.RPDO1_BASE, cp.SDO_TX_BASE, cp.SDO_RX_BASE, cp.HEARTBEAT_BASE):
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
        assert od[0x1000].default & 0xFFFF == 0x0198  # CiA 408
        assert mapped == [0x60410010, 0x66010120]  # status word, axis actual position INT32
        assert (od[0x1800][2].default, od[0x1800][5].default) == (255, 0)  # silent until configured
        assert od[0x1400][1].default == cp.RPDO1_BASE + node_id
        assert [od[0x1600][k].default for k in (1, 2)] == [0x60400010, 0x66000120]  # control word, set-point
        assert (od[0x6600][2].default, od[0x6600][3].default) == (1, -6)  # metre, micro
    with pytest.raises(ValueError, match="encoder"):
        cp.eds_path("valve")
