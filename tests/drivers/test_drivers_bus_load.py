"""The bus budget from a rig's own PDO layouts, against figures worked out by hand from the CAN frame format.

A classic (CAN 2.0A) data frame with n data bytes, as CiA 301 devices send them (ISO 11898-1): SOF 1, identifier
11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15, CRC delimiter 1, ACK slot and delimiter 2, EOF 7 = 44 + 8n
bits, then the 3-bit intermission before the next frame: 47 + 8n. Stuff bits go in after every five equal
bits from SOF to the end of the CRC (34 + 8n bits); the worst case is one per four bits after the first:
⌊(34 + 8n − 1)/4⌋ (Davis et al., Controller Area Network schedulability analysis, 2007; the one convention of
drivers.canopen.protocol.frame_bits).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.canopen import BusBudgetError, check_budget, rig_bus_loads
from drivers.canopen import protocol as cp
from drivers.canopen.rig import default_rig, load_rig
from tests.drivers.rig_files import ONE_BUS, THREE_BUSES, TWO_BUSES, rig_text, write_rig
from tests.helpers import REPO_ROOT

CONFIGS = REPO_ROOT / "configs"


def bits(n: int) -> int:
    """Worst-case bits of an n-byte frame, written out from the frame format."""
    fields = 1 + 11 + 1 + 1 + 1 + 4 + 8 * n + 15 + 1 + 2 + 7
    stuffed_span = 1 + 11 + 1 + 1 + 1 + 4 + 8 * n + 15  # SOF .. CRC
    return fields + 3 + (stuffed_span - 1) // 4


SYNC, HEARTBEAT, ENCODER, DRIVE6 = bits(0), bits(1), bits(5), bits(6)


def test_frame_lengths_are_the_frame_format_with_worst_case_stuffing() -> None:
    assert [bits(n) for n in (0, 1, 5, 6, 7, 8)] == [55, 65, 105, 115, 125, 135]
    assert bits(8) == 44 + 64 + (34 + 64 - 1) // 4 + 3
    assert all(cp.frame_bits(n) == bits(n) for n in range(9))
    assert all(cp.frame_bits(n, worst_case_stuffing=False) == 47 + 8 * n for n in range(9))


def test_our_legs_at_400_hz_are_the_hand_count() -> None:
    # per cycle: SYNC, six 5-byte encoder TPDOs, six 6-byte RPDOs (control word + set-point), six 6-byte status
    # TPDOs every 10th SYNC; per second: twelve node heartbeats and the controller's at 10 Hz
    per_s = 400 * (SYNC + 6 * ENCODER + 6 * DRIVE6) + 40 * 6 * DRIVE6 + 13 * 10 * HEARTBEAT
    assert per_s == 586_050
    (load,) = rig_bus_loads(default_rig(), 400.0)
    assert load.bus == "a" and load.bitrate == 1_000_000
    assert load.bits_per_s() == pytest.approx(per_s)
    assert load.percent == pytest.approx(58.605)
    # the fixed-layout figure of protocol.bus_load leaves the controller's heartbeat out
    assert load.percent == pytest.approx(100 * cp.bus_load(400.0) + 0.065)
    assert load.max_rate_hz(70.0) == pytest.approx((700_000 - 13 * 10 * HEARTBEAT) / 1444)


def test_vendor_cia408_drives_count_their_dummy_entries() -> None:
    # cia408-axis.eds: RPDO1 = dummy INTEGER16 + control word + INTEGER32 set-point (8 bytes), status TPDO1 =
    # status word + INTEGER32 actual + dummy UNSIGNED8 (7 bytes)
    (load,) = rig_bus_loads(load_rig(CONFIGS / "rig-cia408.toml"), 400.0)
    per_s = 400 * (SYNC + 6 * ENCODER + 6 * bits(8)) + 40 * 6 * bits(7) + 13 * 10 * HEARTBEAT
    assert per_s == 636_450 and load.bits_per_s() == pytest.approx(per_s)
    (at_500,) = rig_bus_loads(load_rig(CONFIGS / "rig-cia408.toml"), 500.0)
    assert at_500.percent > 70.0 > load.percent


def test_asynchronous_encoders_load_the_bus_by_their_event_timer_not_the_rate() -> None:
    # rig-cia406-linear.toml: position + speed (6 bytes) every 2 ms (transmission type 254, event timer 2 ms)
    rig = load_rig(CONFIGS / "rig-cia406-linear.toml")
    for rate in (200.0, 400.0):
        (load,) = rig_bus_loads(rig, rate)
        per_s = rate * (SYNC + 6 * DRIVE6) + 6 * 500 * DRIVE6 + rate / 10 * 6 * DRIVE6 + 13 * 10 * HEARTBEAT
        assert load.bits_per_s() == pytest.approx(per_s)


def test_a_slower_drive_status_costs_less(tmp_path: Path) -> None:
    slow = load_rig(write_rig(tmp_path, "slow.toml", rig_text(extra_drive="transmission_type = 40")))
    (load,) = rig_bus_loads(slow, 400.0)
    assert load.bits_per_s() == pytest.approx(400 * (SYNC + 6 * ENCODER + 6 * DRIVE6) + 10 * 6 * DRIVE6
                                              + 13 * 10 * HEARTBEAT)


def test_each_bus_carries_its_nodes_and_sync_and_the_controller_heartbeat_go_on_every_bus(tmp_path: Path) -> None:
    two = rig_bus_loads(load_rig(write_rig(tmp_path, "two.toml", TWO_BUSES)), 1000.0)
    # three legs a bus: SYNC, 3 encoder TPDOs, 3 RPDOs, 3 status TPDOs every 10th SYNC; 6 + 1 heartbeats
    per_bus = 1000 * (SYNC + 3 * ENCODER + 3 * DRIVE6) + 100 * 3 * DRIVE6 + 7 * 10 * HEARTBEAT
    assert per_bus == 754_050
    assert [b.bus for b in two] == ["a", "b"]
    assert [b.bits_per_s() for b in two] == [pytest.approx(per_bus)] * 2
    assert {f.can_id for f in two[0].frames} & {f.can_id for f in two[1].frames} == {0x080, 0x77F}
    assert {0x181, 0x182, 0x183, 0x211, 0x212, 0x213} <= {f.can_id for f in two[0].frames}
    three = rig_bus_loads(load_rig(write_rig(tmp_path, "three.toml", THREE_BUSES)), 1000.0)
    per_bus = 1000 * (SYNC + 2 * ENCODER + 2 * DRIVE6) + 100 * 2 * DRIVE6 + 5 * 10 * HEARTBEAT
    assert [b.bits_per_s() for b in three] == [pytest.approx(per_bus)] * 3 and per_bus == 521_250


def test_a_bus_over_the_budget_is_one_line_with_the_bus_its_load_and_the_fixes(tmp_path: Path) -> None:
    one = load_rig(write_rig(tmp_path, "one.toml", ONE_BUS))
    with pytest.raises(BusBudgetError) as error:
        check_budget(rig_bus_loads(one, 1000.0), 70.0, one)
    line = str(error.value)
    assert "\n" not in line and 'bus "a"' in line and "145.2 %" in line and "70 % budget" in line
    assert "--rate 478 or less" in line and "a second bus (a [[rig.bus]] table" in line
    assert "drive status" not in line  # the set-points and readings alone are over: no drive status rate fits
    with pytest.raises(BusBudgetError, match=r'bus "a" would be 71\.\d % loaded at 490 Hz.* or a slower drive '
                                             r'status \(rig\.drive\.transmission_type above 10\)$'):
        check_budget(rig_bus_loads(one, 490.0), 70.0, one)  # over by less than the drive status takes
    check_budget(rig_bus_loads(one, 400.0), 70.0, one)
    two = load_rig(write_rig(tmp_path, "two.toml", TWO_BUSES))
    with pytest.raises(BusBudgetError, match=r'bus "a" would be 75\.4 % .*; bus "b" at 75\.4 %\. Fix: a lower rate '
                                             r'\(--rate 927 or less\) or another bus \(one more \[\[rig\.bus\]\]'):
        check_budget(rig_bus_loads(two, 1000.0), 70.0, two)  # 71.5 % without the drive status: not a fix
    check_budget(rig_bus_loads(two, 1000.0), 80.0, two)


def test_the_bit_rate_of_a_bus_scales_its_load(tmp_path: Path) -> None:
    rig = load_rig(write_rig(tmp_path, "slow.toml", rig_text(buses=["a"], bitrates={"a": 500_000})))
    (load,) = rig_bus_loads(rig, 200.0)
    (fast,) = rig_bus_loads(default_rig(), 200.0)
    assert load.bitrate == 500_000 and load.percent == pytest.approx(2 * fast.percent)
