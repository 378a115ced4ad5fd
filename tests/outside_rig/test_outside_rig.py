"""The real path of `stewart run` against a rig that is not this project's simulator (issue 25's last check).

tests/outside_rig runs in its own process: canopen LocalNodes on the shipped CiA 406 rotary and CiA 408 axis
EDS files, on a python-can udp_multicast bus, and an I++ DME server, over a plant whose hidden truth is drawn
from a seed here. `stewart run --can-interface udp_multicast ...` drives it through a 12-pose campaign, and the
log calibrates to that truth. The udp_multicast port is python-can's own configuration (CAN_CONFIG).
"""

from __future__ import annotations

import json
import os
import random
import select
import signal
import subprocess
import sys
from pathlib import Path

from calibration.identify import identify
from hil.demo import calibration_poses
from hil.log import format as fmt
from hil.run import write_default_poses
from kinematics import load_geometry
from tests.helpers import DEFAULT_GEOMETRY, REPO_ROOT, checkout_pythonpath
from tests.hil.test_hil_campaign import pose_error_rms
from tests.outside_rig.truth import hidden_truth

RIG = REPO_ROOT / "configs" / "rig-cia406-cia408.toml"
NOMINAL = load_geometry(DEFAULT_GEOMETRY)
# The rig's canopen nodes answer each SYNC in Python in a process of their own; at 400 Hz on a loaded machine
# their late answers and the loop's 12.5 ms stall bound spoiled one pose's measurement 11 times in a row (CI28),
# and the pose was skipped, rightly. The loop at 400 Hz is the vendor CiA 408 campaign's and the benchmarks'.
RATE_HZ = 200
SEED = 3  # its truth is 2.0 mm off the nominal geometry in pose (pose_error_rms)
RIG_PRIORITY = 10  # SCHED_FIFO: the devices answer in their own time, as hardware does, whatever the load
STARTUP_S = 30.0


def _bus_address() -> tuple[str, int]:
    """A multicast group and port of this test run alone (another run on the machine picks others)."""
    pick = random.Random(os.urandom(8))
    return f"239.{pick.randint(1, 254)}.{pick.randint(0, 255)}.{pick.randint(1, 254)}", pick.randint(20000, 60000)


def _start_rig(group: str, port: int, stderr: Path) -> tuple[subprocess.Popen[str], dict[str, object]]:
    env = {**os.environ, "PYTHONPATH": checkout_pythonpath()}
    with open(stderr, "w", encoding="utf-8") as err:
        rig = subprocess.Popen([sys.executable, "-m", "tests.outside_rig", "--rig", str(RIG), "--can-channel", group,
                                "--can-port", str(port), "--seed", str(SEED),
                                "--realtime", str(RIG_PRIORITY)], cwd=REPO_ROOT, env=env, text=True,
                               stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err)
    assert rig.stdout is not None
    ready, _, _ = select.select([rig.stdout], [], [], STARTUP_S)
    line = rig.stdout.readline() if ready else ""
    if not line:
        rig.kill()
        rig.wait()
        raise AssertionError(f"the outside rig did not come up:\n{stderr.read_text()[-3000:]}")
    return rig, json.loads(line)


def test_stewart_run_on_the_real_path_calibrates_an_outside_rig(tmp_path: Path) -> None:
    poses, log = tmp_path / "poses.csv", tmp_path / "run.mcap"
    write_default_poses(poses, calibration_poses(NOMINAL, 12, seed=4))
    group, port = _bus_address()
    rig, info = _start_rig(group, port, tmp_path / "rig.log")
    try:
        env = {**os.environ, "PYTHONPATH": checkout_pythonpath(), "CAN_CONFIG": json.dumps({"port": port})}
        frame = ",".join(f"{v:.4f}" for v in info["cmm_frame_guess"])  # type: ignore[attr-defined]
        done = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--can-interface", "udp_multicast",
                               "--can-channel", group, "--rig", str(RIG), "--cmm", str(info["cmm"]),
                               f"--cmm-frame={frame}", "--poses", str(poses), "-o", str(log), "--realtime", "0",
                               "--rate", str(RATE_HZ), "--no-progress"],
                              capture_output=True, text=True, timeout=300, cwd=REPO_ROOT, env=env)
    finally:
        rig.send_signal(signal.SIGTERM)
        try:
            rig.wait(timeout=10)
        except subprocess.TimeoutExpired:
            rig.kill()
            rig.wait()
    assert done.returncode == 0, done.stdout + done.stderr + (tmp_path / "rig.log").read_text()[-3000:]
    assert "12 samples (0 carried over), 0 skipped" in done.stdout, done.stdout + done.stderr
    truth = hidden_truth(NOMINAL, SEED)
    result = identify(NOMINAL, fmt.read_samples(log), "48")
    before, after = pose_error_rms(NOMINAL, truth), pose_error_rms(result.geometry, truth)
    assert before > 0.5 and after < before / 20, (before, after)
