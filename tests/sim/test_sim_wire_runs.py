"""Runs on the simulator's timed wire (`stewart sim --bus-timing`, docs/can-protocol.md "The simulator's wire
time"): a campaign within the budget completes (on one bus at 500 Hz, on three at 1 kHz), and an overloaded bus
queues frames as a rig's would."""

from __future__ import annotations

import re
from pathlib import Path

from hil.campaign import CampaignConfig
from hil.demo import calibration_poses
from hil.log import format as fmt
from hil.loop import ControllerConfig, ControllerError
from hil.run import run_session, write_default_poses
from hil.session import Endpoints
from kinematics import load_geometry
from sim_backend.bus_timing import FIFO_FRAMES
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, stewart
from tests.transports import call_sim_process, start_sim_process, stop_sim_process

TOLERANT = ("--stale-cycles", "50")  # a loaded machine's stalls are not what these tests are about
RIDE_ANY_STALLS = ("--max-stalls-per-min", "100000", "--max-stalled-fraction", "1")  # ... nor how many there are


def test_a_short_run_on_the_timed_wire_completes_and_an_overloading_rate_is_refused(tmp_path: Path) -> None:
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,z,roll,pitch,yaw,pose_id\n0,0,1800,0,0,0,1\n100,-50,1750,3,-2,5,2\n")
    log = tmp_path / "run.mcap"
    run = stewart("run", "--sim", "--sim-bus-timing", "--poses", str(poses), "-o", str(log), "--no-progress",
                  *TOLERANT)
    assert run.returncode == 0, run.stderr
    assert "2 samples (0 carried over), 0 skipped" in run.stdout and fmt.read_log(log).complete
    loads = [m.payload["buses"][0] for m in fmt.read_log(log, [fmt.TOPIC_BUS_LOAD]).topic(fmt.TOPIC_BUS_LOAD)]
    assert loads and 0.5 * 58.6 < max(b["measured_pct"] for b in loads) < 1.05 * 58.6
    # the simulator's own wire, with each frame's real stuff bits: below the budget's worst case
    (wire,) = [line for line in run.stdout.splitlines() if line.startswith("simulator's wire (real stuff bits): ")]
    busiest = float(re.search(r"busiest second ([\d.]+) %", wire).group(1))  # type: ignore[union-attr]
    assert "bus a (1000 kbit/s): " in wire and 0.5 * 58.6 < busiest < 58.6, wire
    # 1 kHz on one bus: refused before the simulator starts, whatever the simulator would have shown
    refused = stewart("run", "--sim", "--sim-bus-timing", "--rate", "1000", "--bus-budget", "100", "--poses",
                      str(poses), "-o", str(tmp_path / "fast.mcap"), "--no-progress", "--realtime", "0")
    assert refused.returncode == 1
    assert 'bus "a" would be 145.2 % loaded at 1000 Hz' in refused.stderr and not (tmp_path / "fast.mcap").exists()


def test_an_overloaded_bus_queues_and_drops_frames_and_the_controller_sees_it(tmp_path: Path) -> None:
    # 250 Hz on a 250 kbit/s bus: the load of 1 kHz at 1 Mbit/s (147.8 % worst case), at a rate the host holds;
    # a budget over 100 % lets it through, as nothing but a simulator should
    nominal = load_geometry(DEFAULT_GEOMETRY)
    poses = calibration_poses(nominal, 12, seed=4)[:2]
    proc, endpoints = start_sim_process("--transport", "slcan", "--bus-timing", "--bitrate", "250000",
                                        "--seed", "3", "--cmm-time", "0.1", "--realtime", "20")
    try:
        assert endpoints["can_bitrate"] == 250_000 and endpoints["bus_timing"] is True
        try:
            report = run_session(Endpoints.from_json(endpoints), nominal, poses, [0, 1], tmp_path / "run.mcap",
                                 campaign=CampaignConfig(), controller_config=ControllerConfig(rate_hz=250.0),
                                 progress=False, bus_budget_pct=200.0)
        except ControllerError as error:  # one real outcome: the enabling steps' status answers do not come
            assert "the drives could not be enabled" in str(error)
        else:
            # or the campaign goes on with readings missing, or stops with a reason (a leg behind its late
            # set-points: "tracking error ... exceeds")
            loop = report.loop
            assert report.result.interrupted or loop["stale_cycles"] >= 0.1 * loop["cycles"], (report.result, loop)
        (wire,) = call_sim_process(proc, "bus_timing")["buses"]
    finally:
        stop_sim_process(proc)
    # the wire: the host's FIFO full and dropping, frames waiting many cycles for a free bus
    assert wire["dropped"] > 0 and wire["max_queued"] > FIFO_FRAMES, wire
    assert wire["longest_delay_us"] > 10 * 4000.0, wire


def test_a_campaign_at_1_khz_on_three_buses_keeps_every_bus_under_the_default_budget(tmp_path: Path) -> None:
    """The issue's check: `stewart run --sim --sim-bus-timing --rate 1000` on configs/rig-three-buses.toml (two legs
    a bus: 52.1 % worst case each, docs/can-protocol.md "Three buses at 1 kHz") with the default 70 % budget; every
    bus's computed and measured load on /can/bus_load, and its busiest second on the simulator's wire, under it.
    Two of the twelve poses: the load is the cycle's, not the plan's (the 12-pose run's figures are in
    docs/can-protocol.md). The loop's timing at 1 kHz is the benchmark's (`loop_1khz`): here, beside the simulator's
    three timed wires on the same two cores, its stalls are ridden through, however many."""
    rig = str(REPO_ROOT / "configs" / "rig-three-buses.toml")
    checked = stewart("rig", "check", rig, "--rate", "1000")
    assert checked.returncode == 0 and "budget 70 %" in checked.stdout, checked.stderr
    poses = tmp_path / "poses.csv"
    write_default_poses(poses, calibration_poses(load_geometry(DEFAULT_GEOMETRY), 12, seed=4)[:2])
    log = tmp_path / "run.mcap"
    run = stewart("run", "--sim", "--sim-bus-timing", "--rig", rig, "--rate", "1000", "--poses", str(poses),
                  "-o", str(log), "--no-progress", *TOLERANT, *RIDE_ANY_STALLS, timeout=900)
    assert run.returncode == 0, run.stderr
    done = re.search(r"(\d+) samples \(0 carried over\), (\d+) skipped", run.stdout)
    assert done is not None and int(done.group(1)) + int(done.group(2)) == 2 and int(done.group(1)) > 0, run.stdout
    contents = fmt.read_log(log, [fmt.TOPIC_BUS_LOAD])
    assert contents.complete
    messages = contents.topic(fmt.TOPIC_BUS_LOAD)
    assert len(messages) >= 3  # 1 Hz over the campaign
    for message in messages:
        buses = message.payload["buses"]
        assert [b["bus"] for b in buses] == ["a", "b", "c"]
        assert all(round(b["computed_pct"], 1) == 52.1 and b["measured_pct"] < 70.0 for b in buses), buses
    busiest = [max(m.payload["buses"][k]["measured_pct"] for m in messages) for k in range(3)]
    assert all(0.5 * 52.1 < pct < 70.0 for pct in busiest), busiest  # counted, and never over the budget
    wires = [line for line in run.stdout.splitlines() if line.startswith("simulator's wire (real stuff bits): ")]
    assert len(wires) == 3
    for wire in wires:  # each bus's own wire, with each frame's real stuff bits
        assert 0.3 * 52.1 < float(re.search(r"busiest second ([\d.]+) %", wire).group(1)) < 70.0, wire  # type: ignore[union-attr]
