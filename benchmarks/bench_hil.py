"""HIL figures: the 500 Hz loop against a separate sim process with logging on, and the MCAP writer rate."""

from __future__ import annotations

import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from hil import logformat as fmt
from hil.controller import Controller, ControllerConfig
from hil.logwriter import LogWriter
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.session import SimProcess, open_hardware
from hil.timing import CycleTimer
from kinematics import default_geometry_path, load_geometry

LOOP_SECONDS = float(os.environ.get("STEWART_BENCH_LOOP_S", "60"))
BARE_SECONDS = float(os.environ.get("STEWART_BENCH_BARE_S", "30"))


def bare_loop(seconds: float) -> tuple[float, float]:
    """The machine's own floor: an empty 500 Hz sleep/spin loop on this thread (no I/O, no other threads).

    Returns (p99 lateness µs, % of cycles more than a period late).
    """
    timer = CycleTimer(500.0, ControllerConfig.spin_us)
    late = np.array([timer.wait().lateness_ns for _ in range(int(seconds * 500))]) / 1e3
    over = np.sum(late > timer.period_ns / 1e3) + timer.skipped
    return float(np.percentile(late, 99)), float(100.0 * over / (len(late) + timer.skipped))


def loop() -> dict[str, float]:
    """60 s of the 500 Hz loop, moving, logging everything, sim over slcan-pty in its own process.

    Measured after 30 s of an empty loop on the same thread and scheduling: the machine's own floor.
    """
    geometry = load_geometry(default_geometry_path())
    scheduling = enable_realtime(DEFAULT_PRIORITY)
    bare_p99, bare_overrun = bare_loop(BARE_SECONDS)
    with tempfile.TemporaryDirectory() as folder, \
            SimProcess(seed=0, extra_args=("--realtime", str(DEFAULT_PRIORITY))) as endpoints, \
            open_hardware(endpoints) as (_bus, legs, _cmm), \
            LogWriter(Path(folder) / "loop.mcap") as log:
        config = ControllerConfig(stale_cycles=10**9, overrun_limit=10**9, tracking_error_mm=1e9)  # measure only
        with Controller(legs, geometry, log, config, keep_timing=True) as controller:
            controller.enable()
            time.sleep(1.0)
            stats = controller.stats
            first = len(stats.lateness_ns)
            cpu0, wall0 = time.process_time(), time.monotonic()
            overruns0, missed0 = stats.overruns, stats.missed
            move = 0
            while time.monotonic() - wall0 < LOOP_SECONDS:  # keep the platform moving, as in a campaign
                move += 1
                target = geometry.home + np.array([80.0 * (-1) ** move, 0, 60.0 * (move % 3 - 1), 0, 0.05, 0])
                controller.move_to(target)
                controller.wait_settled(10.0)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            late = np.array(stats.lateness_ns[first:]) / 1e3
            cycles = len(late)
            overruns = stats.overruns - overruns0 + stats.missed - missed0
        written, dropped = log.written, log.dropped
    print(f"[loop: {scheduling}; {cycles} cycles in {wall:.1f} s; {written} messages logged, {dropped} dropped]")
    return {
        "loop_500hz_p50_late_us": float(np.percentile(late, 50)),
        "loop_500hz_p99_late_us": float(np.percentile(late, 99)),
        "loop_500hz_max_late_us": float(late.max()),
        "loop_overrun_pct": 100.0 * overruns / max(cycles, 1),
        "loop_bare_p99_late_us": bare_p99,
        "loop_bare_overrun_pct": bare_overrun,
        "loop_cpu_pct": 100.0 * cpu / wall,
        "loop_cycles_per_s": cycles / wall,
        "loop_log_dropped": float(dropped),
    }


def mcap_write() -> dict[str, float]:
    """Messages per second through LogWriter (queue + JSON + MCAP), and the bare mcap Writer as the baseline."""
    count = 100_000
    payload = {"t_ns": 0, "readings_mm": [512.25, 600.5, 700.125, 650.0, 570.75, 636.5], "age_ns": [1000] * 6}
    rates, bare = [], []
    for _ in range(5):
        start = time.perf_counter()
        with LogWriter(io.BytesIO()) as writer:
            for i in range(count):
                payload["t_ns"] = i
                writer.log(fmt.TOPIC_READINGS, payload, i)
        rates.append(count / (time.perf_counter() - start))
        start = time.perf_counter()
        raw = Writer(io.BytesIO())
        raw.start()
        channel = raw.register_channel(fmt.TOPIC_READINGS, "json", 0)
        for i in range(count):
            payload["t_ns"] = i
            raw.add_message(channel, i, fmt.encode(payload), i)
        raw.finish()
        bare.append(count / (time.perf_counter() - start))
    return {"mcap_write_msgs_per_s": float(np.median(rates)),
            "mcap_bare_writer_msgs_per_s": float(np.median(bare)),
            "mcap_write_ratio_vs_bare": float(np.median(rates) / np.median(bare))}


BENCHMARKS = {"loop": loop, "mcap_write": mcap_write}
