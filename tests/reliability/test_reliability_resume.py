"""Reliability, SIGKILL mid-campaign then `stewart run --resume`: every pose exactly once, loss measured.

`stewart run --sim` runs in its own process (with its simulator as a child process); the test waits until
the log on disk shows a few samples, kills the run with SIGKILL (no handler of its own runs; its log writer
process reads the end of its pipe and closes the file with its footer), then resumes. Samples lost = samples
the run had taken (its progress bar, on stderr) minus samples recovered from the killed log; seconds lost =
kill time minus the last message recovered. Neither the embedded simulator nor the writer process may outlive
their killed parent.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from hil.log import format as fmt
from tests.helpers import REPO_ROOT, samples_logged

OPTIONS = ("--realtime", "0")  # default thresholds and no fault resets: host stalls are ridden through
POSES = [[0, 0, 1800, 0, 0, 0], [60, -30, 1770, 2, -1, 3], [-60, 40, 1830, -2, 3, -2], [30, 80, 1760, 3, 1, -3],
         [-40, -70, 1850, -3, -2, 2], [80, 20, 1790, 1, 2, 1], [-20, 60, 1740, -1, -3, 3], [10, -50, 1820, 2, 3, -1]]


def write_poses(path: Path) -> Path:
    """The plan: eight nearby poses (mm, degrees) with pose ids 100..107."""
    path.write_text("x,y,z,roll,pitch,yaw,pose_id\n" + "".join(
        ",".join(str(v) for v in row) + f",{100 + i}\n" for i, row in enumerate(POSES)))
    return path


def children_of(pid: int) -> list[int]:
    """Live child process ids of `pid` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry.name))
    return out


def wait_gone(pid: int, timeout_s: float) -> bool:
    """True once process `pid` has exited (or is a zombie) within the timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return True
        if state == "Z":
            return True
        time.sleep(0.05)
    return False


def _command_of(pid: int) -> str:
    """The command line of process `pid` (empty once it has gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def kill_mid_campaign(poses: Path, log: Path, stderr_path: Path, after_samples: int) -> dict[str, Any]:
    """Run the campaign, SIGKILL it once the log shows `after_samples` samples; the loss figures."""
    with open(stderr_path, "w") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--sim", "--poses", str(poses), "-o",
                                    str(log), *OPTIONS], stdout=subprocess.DEVNULL, stderr=stderr, cwd=REPO_ROOT)
    try:
        deadline = time.monotonic() + 120
        sim: list[int] = []
        while time.monotonic() < deadline and process.poll() is None:
            sim = sim if len(sim) == 2 else children_of(process.pid)
            if samples_logged(log) >= after_samples:
                break
            time.sleep(0.05)
        assert process.poll() is None, f"the run ended before the kill: {stderr_path.read_text()[-2000:]}"
        killed_ns = time.time_ns()
        os.kill(process.pid, signal.SIGKILL)
        process.wait(10)
        assert len(sim) == 2, f"the run has not its simulator and log writer children: {sim}"
        # the writer finishes the file first: what it still holds of the run, at nice 19 (in CI on a slow
        # stretch of this machine that took over 30 s once); the wait ends as soon as both are gone
        names = {pid: _command_of(pid) for pid in sim}
        outlived = [names[pid] for pid in sim if not wait_gone(pid, 120.0)]
        orphan_gone = not outlived
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
    contents = fmt.read_log(log)
    assert contents.complete  # the writer process finished the file after its parent died
    recovered = len(contents.topic(fmt.TOPIC_SAMPLES))
    progress = [int(n) for n in re.findall(r"(\d+)/8 ", stderr_path.read_text())]
    taken = max(progress, default=recovered)
    last_ns = max(m.log_time_ns for messages in contents.messages.values() for m in messages)
    for pid in sim if not orphan_gone else []:  # never leave the orphaned simulator behind
        with contextlib.suppress(ProcessLookupError):  # it may end meanwhile
            os.kill(pid, signal.SIGTERM)
    return {"taken": taken, "recovered": recovered, "samples_lost": taken - recovered,
            "seconds_lost": (killed_ns - last_ns) / 1e9, "orphan_gone": float(orphan_gone), "outlived": outlived}


def test_sigkill_mid_campaign_then_resume_gives_every_pose_exactly_once(tmp_path: Path) -> None:
    poses = write_poses(tmp_path / "poses.csv")
    log = tmp_path / "run.mcap"
    figures = kill_mid_campaign(poses, log, tmp_path / "run.err", after_samples=3)
    assert figures["recovered"] >= 3 and figures["samples_lost"] <= 1, figures
    assert figures["orphan_gone"], f"outlived its SIGKILLed parent by 120 s: {figures['outlived']}"
    result = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--sim", "--resume", str(log), "--poses",
                             str(poses), "--no-progress", *OPTIONS], capture_output=True, text=True, timeout=240,
                            cwd=REPO_ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"({figures['recovered']} carried over)" in result.stdout
    final = fmt.read_log(log)
    assert final.complete
    ids = [int(m.payload["pose_id"]) for m in final.topic(fmt.TOPIC_SAMPLES)]
    assert sorted(ids) == list(range(100, 108)), ids  # every pose exactly once
    aside = tmp_path / "run.interrupted-1.mcap"
    assert aside.exists() and len(fmt.read_log(aside).topic(fmt.TOPIC_SAMPLES)) == figures["recovered"]
    print(f"\n  SIGKILL after {figures['taken']} samples: {figures['recovered']} recovered, "
          f"{figures['samples_lost']} lost, {figures['seconds_lost']:.2f} s of log lost")
