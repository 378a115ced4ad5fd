"""`stewart sim` as its own process, and python-can's own tools against it."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

import kinematics
from tests.helpers import REPO_ROOT, stewart_here


def test_help_and_bad_arguments() -> None:
    out = stewart_here("sim", "--help")
    assert out.returncode == 0 and "--transport" in out.stdout and "--endpoints" in out.stdout
    bad = stewart_here("sim", "--transport", "usb")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
    nocan = stewart_here("sim", "--transport", "socketcan", "--channel", "vcan9")
    assert nocan.returncode == 2 and "ip link add" in nocan.stderr


def _sigint_by_default() -> None:
    """In the child: SIGINT at its default, so Python turns it into KeyboardInterrupt. A job started in the
    background of a shell (`.ci/run &`) inherits SIGINT ignored, and an interpreter that starts so keeps it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_sim_process_serves_python_can_logger_and_plain_clients(tmp_path: Path) -> None:
    endpoints, truth = tmp_path / "endpoints.json", tmp_path / "truth.toml"
    with (tmp_path / "sim.err").open("w") as sim_err:  # a file, not a pipe nobody reads: the sim logs to it
        sim = subprocess.Popen([sys.executable, "-m", "hil.cli", "sim", "--transport", "slcan", "--slcan-ports",
                                "2", "--seed", "4", "--truth", str(truth), "--endpoints", str(endpoints)],
                               stdout=subprocess.PIPE, stderr=sim_err, text=True, cwd=REPO_ROOT)
    try:
        assert sim.stdout is not None
        printed = json.loads(sim.stdout.readline())
        ep = json.loads(endpoints.read_text())
        assert ep == printed
        assert {"can_interface", "can_channel", "can_bitrate", "cmm_port"} <= set(ep)
        assert ep["can_interface"] == "slcan" and ep["can_bitrate"] == 1_000_000 and len(ep["can_channels"]) == 2
        assert kinematics.load_geometry(truth).name.endswith("-true")
        # its output to files: a pipe nobody reads while it logs every frame fills up and blocks it
        log_out_path, log_err_path = tmp_path / "logger.out", tmp_path / "logger.err"
        with log_out_path.open("w") as out, log_err_path.open("w") as err:
            logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "slcan", "-c",
                                       ep["can_channels"][1], "-b", "1000000", "--bus-kwargs", "sleep_after_open=0"],
                                      stdout=out, stderr=err, text=True, preexec_fn=_sigint_by_default)
        deadline = time.monotonic() + 60
        while "Can Logger (Started" not in log_out_path.read_text() and time.monotonic() < deadline:
            assert logger.poll() is None, f"can.logger ended: {log_err_path.read_text()[-500:]}"
            time.sleep(0.1)
        time.sleep(0.5)  # the logger is up and sees heartbeats
        seen: set[int] = set()
        # a plain python-can client with python-can's stock slcan: NMT start, then SYNCs
        with can.Bus(interface="slcan", channel=ep["can_channel"], bitrate=1_000_000, sleep_after_open=0) as bus:
            bus.send(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False))
            time.sleep(0.05)
            for _ in range(5):
                bus.send(can.Message(arbitration_id=0x80, data=[], is_extended_id=False))
                deadline = time.monotonic() + 0.1
                while time.monotonic() < deadline:
                    msg = bus.recv(0.02)
                    if msg is not None:
                        seen.add(msg.arbitration_id)
            bus.send(can.Message(arbitration_id=0, data=[0x80, 0], is_extended_id=False))
        time.sleep(0.3)
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(timeout=30)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.wait()
            raise AssertionError(f"can.logger did not end within 30 s of SIGINT; its stderr: "
                                 f"{log_err_path.read_text()[-1000:]}") from None
        log_out, log_err = log_out_path.read_text(), log_err_path.read_text()
    finally:
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(timeout=10) == 0
        for stream in (sim.stdout, sim.stderr):
            if stream is not None:
                stream.close()
    assert {0x181, 0x182, 0x183, 0x184, 0x185, 0x186} <= seen, sorted(hex(i) for i in seen)
    logged = {int(x, 16) for x in re.findall(r"ID:\s+([0-9a-fA-F]+)", log_out)}
    assert {0x701, 0x716, 0x080, 0x181, 0x186, 0x000} <= logged, (sorted(map(hex, logged)), log_err[-500:])
