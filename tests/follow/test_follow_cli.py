"""`stewart follow --sim` end to end, driven by a sender written here with socket and struct from docs/follow.md."""

from __future__ import annotations

import math
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hil.log import format as fmt
from hil.loop import ControllerConfig, MotionLimits
from tests.helpers import REPO_ROOT, checkout_pythonpath

RATE_HZ = 500.0  # the stream, as issue 29 has it
LOOP_HZ = ControllerConfig().rate_hz  # the loop, at the default rate
SINE_S, PAUSE_S, RESUME_S = 6.0, 0.6, 1.0
CENTRE = (0.0, 0.0, 1800.0, 0.0, 0.0, 0.0)
BAD_AT, OUTSIDE_AT, LATE_AT = 1000, 1500, 2000  # sample numbers of the first sweep
OUTSIDE = 5
SUMMARY = re.compile(r"samples: received (\d+), followed (\d+), outside (\d+), bad (\d+), late (\d+); "
                     r"latency p50 ([\d.]+) ms, p99 ([\d.]+) ms")


def sweep(t: float) -> list[float]:
    """The sine sweep of issue 29: 0.5 Hz, ±20 mm in x and z, ±1° in roll (mm, degrees)."""
    s = math.sin(2 * math.pi * 0.5 * t)
    return [CENTRE[0] + 20 * s, CENTRE[1], CENTRE[2] + 20 * s, CENTRE[3] + s, CENTRE[4], CENTRE[5]]


def datagram(sequence: int, t: float, pose: list[float], magic: bytes = b"STWP") -> bytes:
    return magic + struct.pack("<I", sequence) + struct.pack("<d", t) + struct.pack("<6d", *pose)


def send_stream(to: tuple[str, int]) -> tuple[int, dict[int, list[float]]]:
    """Sweep, pause, sweep again; with bad, late and unreachable datagrams. (datagrams sent, pose per sequence)."""
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent, poses = 0, {}
    start = time.monotonic()
    plan = [(k, k / RATE_HZ) for k in range(int(SINE_S * RATE_HZ))]
    resume = int(SINE_S * RATE_HZ)
    plan += [(resume + k, SINE_S + PAUSE_S + k / RATE_HZ) for k in range(int(RESUME_S * RATE_HZ))]
    for sequence, t in plan:
        while (left := t - (time.monotonic() - start)) > 0:
            time.sleep(min(left, 0.0005))
        pose = sweep(t)
        if OUTSIDE_AT <= sequence < OUTSIDE_AT + OUTSIDE:
            pose[0] += 500.0  # far outside the workspace box
        poses[sequence] = pose
        out.sendto(datagram(sequence, t, pose), to)
        sent += 1
        if sequence == BAD_AT:
            for bad in (datagram(sequence + 1, t, pose)[:60], datagram(sequence + 1, t, pose, b"STWQ"),
                        datagram(sequence + 1, t, [math.nan] * 6)):
                out.sendto(bad, to)
                sent += 1
        if sequence == LATE_AT:
            out.sendto(datagram(sequence - 10, t, poses[sequence - 10]), to)
            sent += 1
    out.close()
    return sent, poses


def collect(sock: socket.socket, into: list[tuple[float, ...]], stop: threading.Event) -> None:
    sock.settimeout(0.1)
    while not stop.is_set():
        try:
            data = sock.recv(256)
        except TimeoutError:
            continue
        if len(data) == 72 and data[:4] == b"STWM":
            into.append(struct.unpack("<4xId6dII", data))


def lines_of(stream: object, into: queue.Queue[str]) -> None:
    for line in stream:  # type: ignore[attr-defined]
        into.put(line)


def test_a_streamed_sine_sweep_is_followed_fed_back_and_logged(tmp_path: Path) -> None:
    feedback_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    feedback_sock.bind(("127.0.0.1", 0))
    log = tmp_path / "follow.mcap"
    env = {**os.environ, "PYTHONPATH": checkout_pythonpath()}
    process = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "follow", "--sim", "--udp", "127.0.0.1:0", "--feedback",
         f"127.0.0.1:{feedback_sock.getsockname()[1]}", "-o", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT, env=env)
    out: queue.Queue[str] = queue.Queue()
    feedbacks: list[tuple[float, ...]] = []
    stop = threading.Event()
    threads = [threading.Thread(target=lines_of, args=(process.stdout, out)),
               threading.Thread(target=collect, args=(feedback_sock, feedbacks, stop))]
    for thread in threads:
        thread.start()
    try:
        before: list[str] = []  # the bus-load lines of the start come first
        while not (match := re.fullmatch(r"follow: listening on 127\.0\.0\.1:(\d+)\n", line := out.get(timeout=120))):
            before.append(line)
            assert len(before) < 20, before
        sent, poses = send_stream(("127.0.0.1", int(match.group(1))))
        time.sleep(0.3)
        process.send_signal(signal.SIGTERM)
        code = process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
        stop.set()
        for thread in threads:
            thread.join(10)
        feedback_sock.close()
    stdout = "".join(before) + line + "".join(out.queue)
    stderr = process.stderr.read() if process.stderr else ""
    assert code == 0, stderr[-3000:]
    summary = SUMMARY.search(stdout)
    assert summary, stdout
    received, followed, outside, bad, late = (int(summary.group(k)) for k in range(1, 6))
    assert (received, outside, bad, late) == (sent, OUTSIDE, 3, 1)
    assert 0.5 * len(poses) < followed <= len(poses) - OUTSIDE  # two arriving within one cycle: the newest is taken
    cycles = int(re.search(r"(\d+) cycles", stdout).group(1))  # type: ignore[union-attr]
    assert len(feedbacks) >= 0.95 * cycles

    rows = np.array(feedbacks)  # cycle, time s, x y z roll pitch yaw (mm, deg), state, sequence followed
    state, sequence, measured = rows[:, 8].astype(int), rows[:, 9].astype(np.int64), rows[:, 2:8]
    # tracking: after 1 s, away from the refused samples and host stalls, with the latency taken out (best shift)
    first = (state == 16) & (sequence >= RATE_HZ) & (sequence < SINE_S * RATE_HZ) & steady(rows[:, 1])
    first &= (sequence < OUTSIDE_AT - 10) | (sequence > OUTSIDE_AT + 100)
    seq = sequence[first]
    best = min((np.sqrt(np.mean((measured[first] - np.array([sweep((s - d) / RATE_HZ) for s in seq])) ** 2, axis=0))
                for d in range(0, 40)), key=lambda rms: float(rms[0] + rms[2]))
    assert max(best[0], best[1], best[2]) <= 0.5 and max(best[3], best[4], best[5]) <= 0.05, best
    # the stream stopped: braked, then held at rest until it came back
    held = np.flatnonzero((state == 19) & (sequence < SINE_S * RATE_HZ))  # (the end after SIGTERM holds too)
    assert len(held) > 0.3 * PAUSE_S * LOOP_HZ
    still = measured[held[-100:]]
    assert np.ptp(still[:, :3], axis=0).max() < 0.05
    after = np.flatnonzero((state == 16) & (sequence >= SINE_S * RATE_HZ))
    assert len(after) and after[0] > held[-1] and sequence[sequence != 0xFFFFFFFF].max() == max(poses)
    assert np.all(state[(sequence > BAD_AT + 5) & (sequence < OUTSIDE_AT)] == 16)  # bad datagrams: it went on
    assert state[0] == 0 and {16, 19} <= set(state.tolist())  # from the first cycle on: IDLE, ...

    contents = fmt.read_log(log, [fmt.TOPIC_FOLLOW, fmt.TOPIC_EVENTS])
    assert contents.complete
    events = [m.payload["message"] for m in contents.topic(fmt.TOPIC_EVENTS)]
    assert any("SIGTERM received" in e for e in events) and any(e.startswith("samples: received") for e in events)
    assert sum("bad datagram" in e for e in events) == 3
    cycle = [m.payload for m in contents.topic(fmt.TOPIC_FOLLOW)]
    # latency p99 within three cycles: the summary's, or where a host stall held the loop (ridden through, and
    # logged; its samples waited for the loop) the log's, away from the stalls
    p99 = float(summary.group(7))
    if p99 > 3 * 1e3 / LOOP_HZ:
        assert any("host stall" in e for e in events), stdout
        calm = steady(np.array([c["t_ns"] for c in cycle]) / 1e9)
        latency = [c["latency_ns"] for c, ok in zip(cycle, calm, strict=True) if ok and c["latency_ns"] >= 0]
        p99 = float(np.percentile(latency, 99)) / 1e6
    assert p99 <= 3 * 1e3 / LOOP_HZ
    assert {c["mode"] for c in cycle} >= {"FOLLOWING", "HELD"} and any(e.startswith("stream lost") for e in events)
    assert any("workspace" in c["refused"] for c in cycle)
    assert_limited(cycle)


def steady(times_s: np.ndarray, settle_s: float = 0.5) -> np.ndarray:
    """Which cycles (by their deadlines, s) lie `settle_s` or more after the last host stall of the loop (a gap of
    over three periods between deadlines), or after the first cycle."""
    restart = np.r_[True, np.diff(times_s) > 3 / LOOP_HZ]
    since = np.maximum.accumulate(np.where(restart, times_s, -np.inf))
    return np.asarray(times_s - since >= settle_s)


def assert_limited(cycle: list[dict[str, object]]) -> None:
    """The limited set-points of consecutive cycles within the axis velocity and acceleration limits."""
    limits = MotionLimits()
    t = np.array([c["t_ns"] for c in cycle], dtype=np.float64) / 1e9
    pose = np.array([c["limited_mm_deg"] for c in cycle], dtype=np.float64)
    pose[:, 3:] = np.radians(pose[:, 3:])
    dt = np.diff(t)
    velocity = np.diff(pose, axis=0) / dt[:, None]
    regular = np.abs(dt[1:] - dt[:-1]) < 1e-4  # two equal periods in a row (no skipped deadline between)
    acceleration = np.diff(velocity, axis=0)[regular] / dt[1:][regular][:, None]
    assert np.all(np.abs(velocity) <= limits.velocity * 1.01)
    assert np.all(np.abs(acceleration) <= limits.acceleration * 1.05)


def test_a_trajectory_file_is_played_after_a_move_to_its_first_sample(tmp_path: Path) -> None:
    trajectory = tmp_path / "traj.csv"
    rows = ["t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg"]
    rows += [f"{2 + t:.3f},{15 * math.sin(math.pi * t):.6f},10,1810,0,{0.5 * math.sin(math.pi * t):.6f},0"
             for t in np.arange(0.0, 1.0001, 0.01)]  # 1 s, starting at t = 2 s (times need not start at 0)
    trajectory.write_text("\n".join(rows) + "\n")
    log = tmp_path / "file.mcap"
    env = {**os.environ, "PYTHONPATH": checkout_pythonpath()}
    result = subprocess.run([sys.executable, "-m", "hil.cli", "follow", "--sim", "--file", str(trajectory), "-o",
                             str(log), "--scene-rate", "0"], capture_output=True, text=True, timeout=120,
                            cwd=REPO_ROOT, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = SUMMARY.search(result.stdout)
    assert summary and int(summary.group(3)) == int(summary.group(4)) == int(summary.group(5)) == 0, result.stdout
    contents = fmt.read_log(log, [fmt.TOPIC_FOLLOW, fmt.TOPIC_EVENTS, fmt.TOPIC_STATE])
    # a sample a cycle over the file's second, each in the log: not a count of cycles, which a host stall
    # lowers (360 of 400 under load once)
    logged = {c.payload["sequence"] for c in contents.topic(fmt.TOPIC_FOLLOW) if c.payload["sequence"] >= 0}
    assert len(logged) == int(summary.group(2)) > 0.5 * LOOP_HZ, (summary.group(0), len(logged))
    events = [m.payload["message"] for m in contents.topic(fmt.TOPIC_EVENTS)]
    assert any(e.startswith("moving to the trajectory's first sample [0.0, 10.0, 1810.0") for e in events)
    states = [m.payload["state"] for m in contents.topic(fmt.TOPIC_STATE)]
    assert states[:4] == ["ENABLED", "MOVING", "HOLDING", "MOVING"]  # the move, then following
    cycle = [m.payload for m in contents.topic(fmt.TOPIC_FOLLOW)]
    peak = max(c["streamed_mm_deg"][0] for c in cycle if c["streamed_mm_deg"])
    assert 14.9 < peak <= 15.0  # the file's own crest, interpolated
    assert_limited(cycle)
