"""A campaign over SocketCAN, with outside witnesses on the bus (Debian can-utils).

`stewart sim --transport socketcan` and `stewart run --can-interface socketcan --can-channel vcan0,vcan1` run as
separate processes on a rig split over two buses (configs/rig-two-buses.toml: legs 1-3 on vcan0, 4-6 on vcan1), as
on a rig with real legs on can0 and can1; `candump -L vcan0 vcan1` records both buses meanwhile. One
campaign (its processes start slowly under emulation): the CMM's frame and the first pose on a quiet bus, two
more measurements while `cangen` floods the bus with foreign low-priority frames, then `cansend` injects an
EMCY. Then:
- the readings that came over AF_CAN give, by FK, the pose the CMM measured (to within the nominal geometry);
- every frame of /can/rx and /can/tx in the log is in candump's record (same id, data and order; a sent frame
  up to two places off, as the kernel's loopback delivers it), and nothing that candump saw on the bus while the
  controller ran is missing from the log;
- under the flood the loop keeps its deadlines or stops cleanly, and the test says which;
- the outside EMCY gives a controlled stop, in the log.
Runs on vcan0 and vcan1 here or in the guest (tests/socketcan_plugin.py). Under emulation the loop rate is scaled
down by the measured timing factor (the guest runs Python many times slower than the host).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.log import format as fmt
from hil.loop.states import ControllerConfig
from hil.view.viewer import SCENE_RATE_HZ
from kinematics import default_geometry_path, forward_kinematics, load_geometry
from tests import vcan_guest
from tests.guest_timing import guest_speed, inside_guest, scaled_config, timing_factor
from tests.helpers import REPO_ROOT, checkout_pythonpath
from tests.transports import call_sim_process, sim_stderr_so_far, start_sim_process, stop_sim_process

pytestmark = pytest.mark.socketcan
CHANNEL = "vcan0"  # bus a (legs 1-3): the flood and the EMCY go here
RIG = REPO_ROOT / "configs" / "rig-two-buses.toml"  # legs 1-3 on bus a, 4-6 on bus b: one socket per bus
CHANNELS = ",".join(vcan_guest.CHANNELS)  # vcan0 for bus a, vcan1 for bus b
POSES = 12  # the plan: the EMCY stops the campaign after its second pose (campaigns that complete and
            # calibrate run on the virtual bus and slcan)
FLOOD_ID = 0x7E5  # foreign and low-priority: above every id of the leg protocol (heartbeats end at 0x716)
FLOOD_GAP_MS = 1  # cangen -g: one 8-byte frame per ms = 1000 frames/s
TX_SLACK = 2  # places a sent frame may be off in candump's record (check_the_witness)
FLOOD_BITS = 47 + 8 * 8  # classic 11-bit frame, 8 bytes, no stuffing (docs/can-protocol.md)
EMCY_NODE = 0x03  # encoder of leg 3: EMCY id 0x083
EMCY_DATA = "0010010000000000"  # code 0x1000 (generic error, little-endian), register 0x01


CONFIG = scaled_config(ControllerConfig())  # 400 Hz, or in the guest the rate and bounds of its timing factor


# A measurement lasts long enough for the campaign's 10 averaged readings at the loop's rate, three times over:
# under emulation a few cycles in a row now and then get no readings in time (9 of 15 once), too few to be a
# stall that would have the pose measured again.
CMM_TIME_S = max(0.1, 30 / CONFIG.rate_hz)


def rate_hz() -> int:
    """The loop rate: 400 Hz (the default), scaled down by the timing factor under emulation."""
    return round(CONFIG.rate_hz)


# SCHED_FIFO for the controller (its default) and the same priority for the sim: under emulation the other
# processes (candump, pytest) would otherwise starve them of the guest's two CPUs, and a sim below the
# controller answers its SYNCs late whenever a controller thread wakes. Needs root (the guest is); without
# the right both say so and run at normal priority.
CONTROLLER_PRIORITY = SIM_PRIORITY = 20


def run_args(rate: int) -> list[str]:
    """Thresholds in cycles that keep their meaning in seconds at the scaled rate; bounds in seconds, the
    speed and the scene's rate that follow the timing factor (tests.guest_timing.scaled_config)."""
    return ["--rate", str(rate), "--realtime", str(CONTROLLER_PRIORITY), "--no-progress",
            "--stale-cycles", str(max(CONFIG.stale_cycles, rate // 10)), "--time-scale", f"{timing_factor():.2f}",
            "--max-stalled-fraction", f"{CONFIG.max_stalled_fraction:g}",
            "--tracking-error", f"{CONFIG.tracking_error_mm:.1f}", "--speed", f"{guest_speed():.3f}",
            "--scene-rate", f"{SCENE_RATE_HZ / timing_factor():.1f}"]


@pytest.fixture(scope="module")
def can_utils() -> None:
    """candump, cansend and cangen (Debian can-utils); in the guest their absence is an error."""
    missing = [t for t in ("candump", "cansend", "cangen") if shutil.which(t) is None]
    if missing and inside_guest():
        pytest.fail(f"can-utils missing in the guest: {missing}; apt-get install can-utils")
    if missing:
        pytest.skip(f"needs can-utils ({', '.join(missing)}): apt-get install can-utils")


class Candump:
    """`candump -L vcan0` into a file while in the with-block; `frames()` parses its record.

    Its socket gets a receive buffer of `RECEIVE_BUFFER` bytes (as root; a minute of this bus): a witness
    that the scheduler starves for a while must not lose frames, and `-d` reports any it lost all the same.
    """

    RECEIVE_BUFFER = 16 * 1024 * 1024

    def __init__(self, path: Path) -> None:
        self.path = path
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Candump:
        self.handle = self.path.open("wb")
        self.proc = subprocess.Popen(["candump", "-L", "-d", "-r", str(self.RECEIVE_BUFFER), *vcan_guest.CHANNELS],
                                     stdout=self.handle, stderr=subprocess.PIPE)
        time.sleep(0.2 * timing_factor())  # its socket is bound before anything is sent
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGINT)  # candump flushes and exits on SIGINT
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.handle.close()

    def buses_of(self) -> dict[int, set[str]]:
        """The interfaces each CAN id was seen on."""
        seen: dict[int, set[str]] = {}
        for line in self.path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 3 and "#" in parts[2]:
                seen.setdefault(int(parts[2].split("#", 1)[0], 16), set()).add(parts[1])
        return seen

    def frames(self) -> list[tuple[int, str]]:
        """(id, data hex) of every frame, in bus order; an error if candump lost any."""
        out = []
        lines = self.path.read_text().splitlines()
        drops = [line for line in lines if line.startswith("DROPCOUNT")]
        assert not drops, f"candump lost frames (its socket's receive buffer overflowed): {drops[-1]}"
        for line in lines:
            parts = line.split()  # "(1700000000.123456) vcan0 181#0102030405"
            if len(parts) == 3 and "#" in parts[2]:
                can_id, data = parts[2].split("#", 1)
                out.append((int(can_id, 16), data.lower()))
        return out


@pytest.fixture(scope="module")
def sim() -> Iterator[dict[str, Any]]:
    """`stewart sim --transport socketcan` in its own process; its endpoints (and its process, `proc`). One for the
    module: under emulation a sim process takes ~50 s to start (a second campaign may need it)."""
    proc, endpoints = start_sim_process("--transport", "socketcan", "--channel", CHANNELS, "--rig", str(RIG),
                                        "--seed", "11", "--cmm-time", f"{CMM_TIME_S:.2f}",
                                        "--realtime", str(SIM_PRIORITY))
    try:
        yield dict(endpoints, proc=proc)
    finally:
        stop_sim_process(proc)


def write_plan(path: Path, count: int) -> Path:
    """The first `count` poses of the shipped 120-pose plan."""
    lines = (REPO_ROOT / "configs" / "poses-120.csv").read_text().splitlines()
    path.write_text("\n".join(lines[: count + 1]) + "\n")
    return path


def start_run(endpoints: dict[str, Any], plan: Path, log: Path, rate: int) -> subprocess.Popen[str]:
    """`stewart run` over socketcan in its own process."""
    env = dict(os.environ, PYTHONPATH=checkout_pythonpath())
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--can-interface", "socketcan", "--can-channel",
                             CHANNELS, "--rig", str(RIG), "--cmm", endpoints["cmm_port"], "--poses", str(plan),
                             "-o", str(log), *run_args(rate)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO_ROOT, env=env)


def logged_frames(contents: fmt.LogContents, topic: str) -> list[tuple[int, int, str]]:
    """(t_ns, id, data hex) of one direction, in log order."""
    return [(f["t_ns"], f["id"], f["data"]) for m in contents.topic(topic) for f in m.payload["frames"]]


def find_block(record: list[str], block: list[str], slack: int = 0) -> tuple[int, int]:
    """Where in `record` `block` occurs as one contiguous run, with each frame at most `slack` places from its
    own (the same frames, none missing or extra): (start, frames out of place), or (-1, 0)."""
    n = len(block)
    for start in range(len(record) - n + 1):
        window = record[start:start + n]
        if window == block:
            return start, 0
        if slack and sorted(window) == sorted(block):
            used, moved = [False] * n, 0
            for i, frame in enumerate(block):  # the leftmost free match within reach: optimal here
                j = next((j for j in range(max(0, i - slack), min(n, i + slack + 1)) if not used[j] and window[j] == frame), -1)
                if j < 0:
                    break
                used[j], moved = True, moved + (j != i)
            else:
                return start, moved
    return -1, 0


def show(capsys: pytest.CaptureFixture[str], text: str) -> None:
    """A figure on the terminal (the guest's log too)."""
    with capsys.disabled():
        print(f"\n  [socketcan] {text}")


def wait_for_measurements(sim: dict[str, Any], count: int, proc: subprocess.Popen[str], timeout_s: float,
                          since: int = 0) -> bool:
    """Until the sim's CMM has answered `count` measurements after the first `since` (True), or the campaign
    ended (False). Asked of the rig, not read from the log: under emulation the writer process (nice 19) may
    be minutes behind the controller, and the log would show a campaign's progress only after its end."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if call_sim_process(sim["proc"], "cmm_measurements") - since >= count:
            return True
        time.sleep(0.2)
    raise AssertionError(f"fewer than {count} CMM measurements within {timeout_s:.0f} s")


def states_of(contents: fmt.LogContents) -> list[tuple[int, str, str]]:
    """(t_ns, state, reason) of every state change in the log."""
    return [(m.payload["t_ns"], m.payload["state"], m.payload.get("reason", ""))
            for m in contents.topic(fmt.TOPIC_STATE)]


def finish(run: subprocess.Popen[str], timeout_s: float = 300) -> tuple[str, str]:
    """The campaign's output once it ended (killed if it does not)."""
    try:
        return run.communicate(timeout=timeout_s)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()


def send_emcy_and_check_the_stop(run: subprocess.Popen[str], log: Path, rate: int) -> str:
    """cansend an EMCY from outside into a running campaign: a controlled stop, in the log; its figure."""
    assert run.poll() is None, "the campaign ended before the EMCY could be sent"
    emcy_ns = time.monotonic_ns()
    subprocess.run(["cansend", CHANNEL, f"{0x80 + EMCY_NODE:03X}#{EMCY_DATA}"], check=True)
    out, err = finish(run)
    contents = fmt.read_log(log)
    states = states_of(contents)
    rx = logged_frames(contents, fmt.TOPIC_CAN_RX)
    seen = [t for t, i, d in rx if i == 0x80 + EMCY_NODE and d == EMCY_DATA]
    events = [m.payload["message"] for m in contents.topic(fmt.TOPIC_EVENTS)][-12:]
    heard = f"in /can/rx {(seen[0] - emcy_ns) / 1e6:.0f} ms after cansend" if seen else "not in /can/rx"
    assert run.returncode != 0, (f"the campaign went on after an EMCY ({heard}); states after it: "
                                 f"{[x for x in states if x[0] >= emcy_ns]}; the last events: {events}; "
                                 f"stdout: {out[-1500:]}; stderr: {err[-1500:]}")
    assert contents.complete, contents.damage  # closed cleanly
    # the campaign goes on (a move may end or begin) until the next health check finds the EMCY: then the
    # stop, and nothing after it
    after = [(t, s, r) for t, s, r in states if t >= emcy_ns]
    stop = next((k for k, (_, s, _) in enumerate(after) if s == "STOPPING"), len(after))
    after = after[stop:]
    assert [s for _, s, _ in after] == ["STOPPING", "FAULT"] and "EMCY" in after[1][2], states[-4:]
    assert seen, "the outside EMCY is not in /can/rx"
    return (f"cansend EMCY 0x{0x80 + EMCY_NODE:03X}#{EMCY_DATA} from outside: STOPPING -> FAULT "
            f"{(after[1][0] - emcy_ns) / 1e6:.0f} ms later at {rate} Hz, exit {run.returncode}; "
            f"reason: {after[1][2][:80]}")


def check_the_witness(contents: fmt.LogContents, bus: list[tuple[int, str]]) -> tuple[int, int]:
    """Every logged frame is in candump's record, per CAN id in order, and no frame on the bus while the
    controller logged is missing from the log; the flood's frames (foreign: the log keeps what it received of
    them) in candump's order. The frames matched, and the sent ones out of place."""
    rx, tx = logged_frames(contents, fmt.TOPIC_CAN_RX), logged_frames(contents, fmt.TOPIC_CAN_TX)
    assert rx and tx
    tx_ids, rx_ids = {i for _, i, _ in tx}, {i for _, i, _ in rx}
    assert not tx_ids & rx_ids, "a CAN id both sent and received by the controller"
    # per CAN id: the logged frames are one block of candump's record of that id (none in between missing), the
    # sent ones up to TX_SLACK places off: af_can's loopback queues a sent frame on its CPU's backlog, and a drive's
    # RPDO goes out from two threads (the loop's, a command's). 9 adjacent swaps in 20,000 frames sent under one
    # lock from two threads on the guest's two CPUs, none on one CPU (CI28 failed on one).
    matched, first, moved = 0, len(bus), 0
    for name, logged, ids, slack in (("rx", rx, rx_ids, 0), ("tx", tx, tx_ids, TX_SLACK)):
        for can_id in sorted(ids - {FLOOD_ID}):
            on_bus = [k for k, (i, _) in enumerate(bus) if i == can_id]
            block, record = [d for _, i, d in logged if i == can_id], [bus[k][1] for k in on_bus]
            at, out_of_place = find_block(record, block, slack)
            assert at >= 0, f"{name} 0x{can_id:03X}: the logged frames are not one block of candump's record " \
                            f"({len(block)} logged, {len(on_bus)} on the bus): {first_difference(block, record)}"
            matched, moved = matched + len(block), moved + out_of_place
            if len(set(block)) > 1:  # where the log began: an id whose data change (a heartbeat's repeat)
                first = min(first, on_bus[at])
    flood_on_bus = iter(d for i, d in bus if i == FLOOD_ID)
    flood_logged = [d for _, i, d in rx if i == FLOOD_ID]
    assert flood_logged and all(d in flood_on_bus for d in flood_logged), "flood frames not in candump's order"
    others = [(i, d) for i, d in bus[first:] if i not in rx_ids | tx_ids]
    assert not others, f"frames on the bus that the log lacks: {others[:5]}"
    return matched + len(flood_logged), moved


def first_difference(block: list[str], record: list[str]) -> str:
    """Where one id's logged frames and candump's record part, from the start where they agree longest."""
    def agree(start: int) -> int:
        return next((i for i, d in enumerate(block) if record[start + i:start + i + 1] != [d]), len(block))
    start = max(range(len(record) or 1), key=agree)
    i = agree(start)
    return f"from frame {i} of the log: logged {block[i:i + 4]}, candump {record[start + i:start + i + 4]}"


def check_the_readings(log: Path) -> str:
    """The averaged readings that came over AF_CAN give, by FK on the nominal geometry, the pose the CMM
    measured, within what the nominal geometry is off the simulator's truth (mm and tenths of a degree)."""
    samples = fmt.read_samples(log)
    geometry = load_geometry(default_geometry_path())
    off = np.array([forward_kinematics(geometry, r, p) - p for r, p in zip(samples.readings, samples.poses,
                                                                             strict=True)])
    position_mm, angle_deg = np.abs(off[:, :3]).max(), np.degrees(np.abs(off[:, 3:]).max())
    assert position_mm < 10.0 and angle_deg < 0.5, (position_mm, angle_deg)
    return f"{len(samples)} poses measured, FK of the readings within {position_mm:.2f} mm, {angle_deg:.3f} deg"


def test_a_campaign_on_af_can_witnessed_by_candump_through_a_foreign_flood_until_an_outside_emcy(
        can_utils: None, sim: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """That a campaign completes and its log calibrates is proven on the other transports
    (tests/hil/test_hil_campaign.py, tests/hil/test_hil_cli.py); here, what the kernel's bus shows: the readings
    are the legs', candump saw every logged frame, a flood of foreign frames is ridden through or stops the loop
    cleanly (which, is printed), and an EMCY from cansend stops the campaign (in a second campaign if the flood
    had stopped the first)."""
    plan, log, rate = write_plan(tmp_path / "poses.csv", POSES), tmp_path / "run.mcap", rate_hz()
    load = 1000 / FLOOD_GAP_MS * FLOOD_BITS / 1e6
    start = time.monotonic()
    before_run = call_sim_process(sim["proc"], "cmm_measurements")
    with Candump(tmp_path / "candump.log") as dump:
        run = start_run(sim, plan, log, rate)
        try:
            # the CMM's frame (one measurement), then the first pose on a quiet bus
            assert wait_for_measurements(sim, 2, run, 900, before_run), finish(run)[1][-3000:]
            flood_ns = time.monotonic_ns()
            flood = subprocess.Popen(["cangen", CHANNEL, "-I", f"{FLOOD_ID:X}", "-L", "8", "-D", "r",
                                      "-g", str(FLOOD_GAP_MS)], stderr=subprocess.PIPE)
            try:
                running = wait_for_measurements(sim, 4, run, 900, before_run)  # two more poses
            finally:
                flood.send_signal(signal.SIGINT)
                flood.wait(timeout=10)
            flood_end_ns = time.monotonic_ns()
            ended = ""
            if running:
                emcy = send_emcy_and_check_the_stop(run, log, rate)
            else:
                ended = finish(run)[1]
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
    campaign_s = time.monotonic() - start
    contents = fmt.read_log(log)
    assert contents.complete, contents.damage
    states = states_of(contents)
    period_ns = 1e9 / rate
    during = [m.payload for m in contents.topic(fmt.TOPIC_TIMING) if flood_ns <= m.payload["t_ns"] <= flood_end_ns]
    before = [m.payload for m in contents.topic(fmt.TOPIC_TIMING) if m.payload["t_ns"] < flood_ns]
    missed = sum(t["lateness_ns"] > period_ns for t in during)
    missed_before = sum(t["lateness_ns"] > period_ns for t in before)
    foreign = sum(1 for _, i, _ in logged_frames(contents, fmt.TOPIC_CAN_RX) if i == FLOOD_ID)
    assert during, (f"the campaign ended before the flood (exit {run.returncode}): {ended[-2000:]}\n"
                    f"the sim's stderr: {sim_stderr_so_far(sim['proc'])[-2000:]}")
    assert foreign > 0
    if running:
        assert not [s for t, s, _ in states if s == "FAULT" and t <= flood_end_ns], states[-4:]
        verdict = (f"kept its deadlines: {missed} of {len(during)} cycles late by over a period "
                   f"({missed / len(during):.2%}; before the flood {missed_before / max(1, len(before)):.2%})")
    else:
        faults = [(t, r) for t, s, r in states if s == "FAULT" and t >= flood_ns]
        assert faults and "STOPPING" in [s for _, s, _ in states], (
            f"the campaign ended during the flood without a controlled stop (exit {run.returncode}); states "
            f"{states[-4:]}; its stderr: {ended[-2000:]}\nthe sim's stderr: {sim_stderr_so_far(sim['proc'])[-1500:]}")
        verdict = f"stopped cleanly (STOPPING -> FAULT): {faults[0][1][:100]}"
        since = call_sim_process(sim["proc"], "cmm_measurements")
        run = start_run(sim, plan, tmp_path / "emcy.mcap", rate)
        try:
            assert wait_for_measurements(sim, 1, run, 900, since), finish(run)[1][-3000:]
            emcy = send_emcy_and_check_the_stop(run, tmp_path / "emcy.mcap", rate)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
    readings = check_the_readings(log)
    matched, moved = check_the_witness(contents, dump.frames())
    buses = dump.buses_of()  # each leg's frames on its own bus, SYNC on both (configs/rig-two-buses.toml)
    assert [buses.get(0x180 + leg) for leg in range(1, 7)] == [{"vcan0"}] * 3 + [{"vcan1"}] * 3, buses
    assert buses.get(0x080) == {"vcan0", "vcan1"}, buses
    flood_s = (flood_end_ns - flood_ns) / 1e9
    reached = foreign / max(flood_s, 1e-9) * FLOOD_BITS / 1e6  # what cangen got onto the bus, not what it asked
    show(capsys, f"campaign at {rate} Hz (timing factor {timing_factor():.1f}), {campaign_s:.0f} s: {readings} of "
                 f"the CMM's pose; candump {len(dump.frames())} frames, all {matched} logged ones in its record, "
                 f"each id in order ({moved} sent frames swapped by the loopback), none on the bus missing from the log")
    show(capsys, f"cangen flood 0x{FLOOD_ID:X}, asked 8 bytes every {FLOOD_GAP_MS} ms = {load:.1%} of 1 Mbit/s, "
                 f"reached {foreign} frames in {flood_s:.0f} s = {reached:.1%}, at {rate} Hz (timing factor "
                 f"{timing_factor():.1f}): the loop {verdict}")
    show(capsys, emcy)
