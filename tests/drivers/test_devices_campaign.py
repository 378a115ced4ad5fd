"""Vendor-style devices over slcan-pty to `stewart sim --rig` in its own process: each stale, frozen and alarm
fault ends in a controlled stop within its bound on each encoder layout, and vendor CiA 408 drives run a 12-pose
campaign that identifies the hidden truth within the noise. That every encoder layout reads the true legs after
the start-up is proven per layout in test_devices_layouts.py; that such readings calibrate, by the campaigns."""

from __future__ import annotations

import dataclasses
import io
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from calibration.identify import identify
from drivers.canopen.encoders import FROZEN_MM
from hil.log import format as fmt
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig, State
from hil.run import run_session
from hil.session import Endpoints, SimProcess, open_hardware
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, campaign_poses
from tests.hil.test_hil_campaign import pose_error_rms
from tests.reliability.test_reliability_faults import log_messages
from tests.transports import ProcessRig

NOMINAL = load_geometry(DEFAULT_GEOMETRY)
LAYOUTS = {"ours": "rig-ours.toml", "cia406-linear": "rig-cia406-linear.toml",
           "cia406-rotary": "rig-cia406-rotary.toml"}
STALE_CYCLES = 5
CONFIG = ControllerConfig(stale_cycles=STALE_CYCLES)
# the vendor layout's campaign at 400 Hz; a slow stretch of this shared machine stalled the loop for 6.3 s of a
# minute once (the longest 740 ms), and the stall budget stopped it, rightly: not what that test is about
RIDES_ANY_STALLS = ControllerConfig(rate_hz=400.0, max_stalled_fraction=1.0, max_stalls_per_min=1_000_000,
                                    max_stall_s=30.0)


def rig_path(layout: str) -> str:
    """The shipped rig file of a layout."""
    return str(REPO_ROOT / "configs" / LAYOUTS[layout])


class DevicesRig(ProcessRig):
    """`stewart sim --transport slcan --rig RIG` in its own process, faults through its control channel."""

    def __init__(self, layout: str) -> None:
        self.name, self.rig_path = layout, rig_path(layout)
        super().__init__("--transport", "slcan", "--rig", self.rig_path)

    def endpoints_for_host(self) -> Endpoints:
        """How the controller opens it: the sim's endpoints and the same rig file."""
        return dataclasses.replace(Endpoints.from_json(self.endpoints), rig=self.rig_path)


# fault -> (sim call, words in the stop reason); all three apply to every layout: without a status byte the alarm
# comes as the EMCY 0x7305 alone, and a frozen chain without a counter shows once the legs move.
FAULTS = {
    "encoder dropped": ("drop_encoder", "stale encoder data"),
    "encoder frozen": ("freeze_encoder", "stale encoder data"),
    "encoder alarm": ("encoder_alarm", "leg 3"),
}
HEALTH_EVERY = CONFIG.health_every  # EMCY (the alarm of every layout) is found at a node-health check
FROZEN_MOVE_MM = 10.0  # the platform goes up this much after a freeze
LEG = 3


@pytest.fixture(scope="module", params=list(LAYOUTS))
def devices_rig(request: pytest.FixtureRequest) -> Iterator[DevicesRig]:
    """One sim process per layout for all its fault cases."""
    rig = DevicesRig(request.param)
    yield rig
    rig.close()


def _reference_ns(buffer: io.BytesIO, fault: str, inject_ns: int, stop_ns: int, moves: bool) -> int:
    """When the fault became detectable, on the host's clock from the logged frames (/can/rx): the last frame of
    leg 3's encoder (dropped), its last changed frame (frozen), the first EMCY of it (alarm); for a frozen chain
    without a counter, when leg 3's set-point had moved more than the plausibility threshold since the injection."""
    rx = [f for m in log_messages(buffer, fmt.TOPIC_CAN_RX) for f in m["frames"] if f["t_ns"] <= stop_ns]
    tpdo = [f for f in rx if f["id"] == 0x180 + LEG]
    if fault == "encoder alarm":
        return next(f["t_ns"] for f in rx if f["id"] == 0x080 + LEG and f["t_ns"] >= inject_ns)
    if fault == "encoder dropped":
        return tpdo[-1]["t_ns"]
    if not moves:
        return next(f["t_ns"] for f, g in zip(reversed(tpdo), reversed(tpdo[:-1]), strict=False) if f["data"] != g["data"])
    setpoints = [(m["t_ns"], m["setpoints_mm"][LEG - 1]) for m in log_messages(buffer, fmt.TOPIC_SETPOINTS)]
    at_injection = next(v for t, v in reversed(setpoints) if t <= inject_ns)
    return next(t for t, v in setpoints if t > inject_ns and abs(v - at_injection) > FROZEN_MM)


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_fault_stops_within_its_bound_on_each_layout(
        devices_rig: DevicesRig, fault: str, capsys: pytest.CaptureFixture[str]) -> None:
    call, expected = FAULTS[fault]
    devices_rig.call("clear_faults")
    moves = fault == "encoder frozen" and devices_rig.name != "ours"  # no counter: only motion shows it
    buffer = io.BytesIO()
    with open_hardware(devices_rig.endpoints_for_host()) as (_bus, legs, _cmm):
        legs.reset_faults()
        with LogWriter(buffer) as log, Controller(legs, NOMINAL, log, CONFIG) as controller:
            controller.enable()
            controller.move_to(NOMINAL.home + np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0]))
            controller.wait_settled(5.0)
            time.sleep(0.05)
            assert controller.state == State.HOLDING, controller.fault_reason
            inject_ns = time.monotonic_ns()
            devices_rig.call(call, LEG)
            if moves:
                controller.move_to(NOMINAL.home + np.array([0.0, 0.0, 20.0 + FROZEN_MOVE_MM, 0.0, 0.0, 0.0]))
            deadline = time.monotonic() + 3.0
            while controller.state != State.FAULT and time.monotonic() < deadline:
                time.sleep(0.001)
            stop_ns = time.monotonic_ns()
            reason, state = controller.fault_reason, controller.state
        legs.reset_faults()
    devices_rig.call("clear_faults")
    assert state == State.FAULT, f"{fault}: no controlled stop within 3 s"
    assert expected in reason, reason
    reference_ns = _reference_ns(buffer, fault, inject_ns, stop_ns, moves)
    after = [m for m in log_messages(buffer, fmt.TOPIC_SETPOINTS) if reference_ns < m["t_ns"] < stop_ns]
    with capsys.disabled():
        print(f"\n  [{devices_rig.name}] {fault}: stopped {(stop_ns - reference_ns) / 1e6:.1f} ms after it became "
              f"detectable{' (platform moving)' if moves else ''}, {len(after)} set-points in between; "
              f"reason: {reason[:100]}")
    if fault == "encoder alarm":  # within two health checks: the EMCY may reach the host just after one
        assert len(after) <= 2 * HEALTH_EVERY + 1, reason
    else:  # k = stale_cycles: at most k set-points after the last good reading (one more for the pipeline)
        assert len(after) <= STALE_CYCLES + 1, reason


def test_a_cia408_campaign_at_400_hz_drives_vendor_axes_in_their_own_layout(tmp_path: Path) -> None:
    """The vendor-style CiA 408 drives of configs/rig-cia408.toml (fixed mapping with a dummy INT16 first, TPDO
    silent by default, local mode until configured) at nodes 0x11..0x16: the campaign completes and calibrates;
    the log shows the start-up's SDO writes, the RPDOs in that EDS's layout and the profile's states."""
    truth, log = tmp_path / "truth.toml", tmp_path / "run.mcap"
    path = str(REPO_ROOT / "configs" / "rig-cia408.toml")
    with SimProcess(seed=12, truth=truth, extra_args=("--cmm-time", "0.1", "--rig", path)) as endpoints:
        report = run_session(dataclasses.replace(endpoints, rig=path), NOMINAL, campaign_poses(), list(range(12)), log,
                             controller_config=RIDES_ANY_STALLS, progress=False)
    assert report.result.taken == list(range(12)) and not report.result.interrupted, report.result.interrupted
    result = identify(NOMINAL, fmt.read_samples(log), "48")
    assert 0.3 < result.reduced_chi2 < 3.0
    assert pose_error_rms(result.geometry, load_geometry(truth)) < 0.05 * pose_error_rms(NOMINAL, load_geometry(truth))
    buffer = io.BytesIO(log.read_bytes())
    tx = [f for m in log_messages(buffer, fmt.TOPIC_CAN_TX) for f in m["frames"]]
    rx = [f for m in log_messages(buffer, fmt.TOPIC_CAN_RX) for f in m["frames"]]
    # the start-up, by hand from CiA 301: expedited SDO downloads to 0x600 + id, index LE in bytes 1-2, sub in 3
    written = {(f["id"] - 0x600, int.from_bytes(bytes.fromhex(f["data"])[1:3], "little"), bytes.fromhex(f["data"])[3])
               for f in tx if 0x611 <= f["id"] <= 0x616 and int(f["data"][:2], 16) & 0xE0 == 0x20}
    for nid in range(0x11, 0x17):
        assert {(nid, 0x6042, 0), (nid, 0x6043, 0), (nid, 0x1800, 2), (nid, 0x1016, 1)} <= written
    # the RPDO in that EDS's layout: dummy INT16, control word, 0x6600:1 INT32 in µm
    ids = [f["id"] for f in tx if 0x211 <= f["id"] <= 0x216]
    rpdos = [bytes.fromhex(f["data"]) for f in tx if 0x211 <= f["id"] <= 0x216]
    assert rpdos and all(len(d) == 8 for d in rpdos)
    words = [int.from_bytes(d[2:4], "little") for d in rpdos]
    assert words.count(0x000F) > 0.95 * len(words)  # R|M|H|D in motion; the steps and the HOLD at the end
    logged = {round(v * 1000) for m in log_messages(buffer, fmt.TOPIC_SETPOINTS) for v in m["setpoints_mm"]}
    in_motion = [(i, int.from_bytes(d[4:8], "little", signed=True)) for i, d, w in zip(ids, rpdos, words, strict=True)
                 if w == 0x000F]
    # = the logged set-points; aside, the enable's one per drive (the idle loop repeats it until the loop takes over),
    # and the measured readings of each recovery after the drives' watchdog fired in a stall (a loaded machine)
    recoveries = sum("stopped on their watchdog" in m["message"] for m in log_messages(buffer, fmt.TOPIC_EVENTS))
    assert len({(i, c) for i, c in in_motion if c not in logged}) <= 6 * (1 + recoveries)
    status = [(f["id"], int.from_bytes(bytes.fromhex(f["data"])[:2], "little") & 0x0F) for f in rx
              if 0x191 <= f["id"] <= 0x196]
    assert sum(s == 0b1111 for _, s in status) > 0.8 * len(status)  # ACTIVE in motion
    last = {can_id: s for can_id, s in status}
    assert last == dict.fromkeys(range(0x191, 0x197), 0b1011)  # HOLD at the end (the default)
