"""HIL figures: the loop against a separate sim process with logging on (500 Hz and 1 kHz), the MCAP writer
rate, and campaign_completion: default `stewart run --sim` campaigns in a row, how many completed."""

from __future__ import annotations

import cProfile
import io
import math
import os
import pstats
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from hil.log import format as fmt
from hil.log.process import ProcessLogWriter
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig
from hil.loop.timing import CycleTimer
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.session import SimProcess, open_hardware
from kinematics import default_geometry_path, load_geometry

LOOP_SECONDS = float(os.environ.get("STEWART_BENCH_LOOP_S", "60"))
BARE_SECONDS = float(os.environ.get("STEWART_BENCH_BARE_S", str(LOOP_SECONDS)))  # as long: the counts compare
LOOP_REPEATS = int(os.environ.get("STEWART_BENCH_LOOP_REPEATS", "3"))
RATE_HZ = 500.0  # of the loop and of the empty loops that measure the machine
# "process" (what `stewart run` uses: hil.log.process) or "thread" (hil.log.writer in the control process)
LOG_WRITER = os.environ.get("STEWART_BENCH_LOG_WRITER", "process")
PROFILE_ROWS = 25  # functions shown by loop_profile
CAMPAIGNS = int(os.environ.get("STEWART_BENCH_CAMPAIGNS", "10"))
BUSY_BESIDE = os.environ.get("STEWART_BENCH_BUSY", "") not in ("", "0")  # a busy loop beside the campaigns
KEEP_FAILED = os.environ.get("STEWART_BENCH_KEEP_FAILED", "")  # a folder for the logs of campaigns that stopped
REPO_ROOT = Path(__file__).resolve().parents[1]


def bare_loop(seconds: float, rate_hz: float = RATE_HZ) -> tuple[float, float, int]:
    """The machine's own floor: an empty sleep/spin loop at `rate_hz` on this thread (no I/O, no other threads).

    Returns (p99 lateness µs, % of cycles more than a period late, how many cycles that is).
    """
    timer = CycleTimer(rate_hz, ControllerConfig.spin_us)
    late = np.array([timer.wait().lateness_ns for _ in range(int(seconds * rate_hz))]) / 1e3
    over = int(np.sum(late > timer.period_ns / 1e3)) + timer.skipped
    return float(np.percentile(late, 99)), float(100.0 * over / (len(late) + timer.skipped)), over


def stall_probe(cpu: int, seconds: float) -> list[tuple[int, int]]:
    """An empty 500 Hz loop pinned to `cpu`: the (start, end) `time.monotonic_ns()` of every gap between two
    wake-ups longer than two periods, i.e. every time this CPU did not run the loop for a whole period."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    enable_realtime(DEFAULT_PRIORITY)
    timer = CycleTimer(RATE_HZ, ControllerConfig.spin_us)
    stalls, previous = [], time.monotonic_ns()
    for _ in range(int(seconds * RATE_HZ)):
        timer.wait()
        now = time.monotonic_ns()
        if now - previous > 2 * timer.period_ns:
            stalls.append((previous, now))
        previous = now
    return stalls


def machine_floor() -> dict[str, float]:
    """Two empty 500 Hz loops at once, one per CPU, each in its own process: how often and how long each CPU
    stopped running its loop, and how many of those stops hit both CPUs at the same time (a pause of the
    whole machine, which no scheduling inside it can avoid). `STEWART_BENCH_LOOP_S` seconds (default 60)."""
    from tests.helpers import checkout_pythonpath

    cpus = sorted(os.sched_getaffinity(0))[:2] if hasattr(os, "sched_getaffinity") else [0]
    probes = [subprocess.Popen([sys.executable, __file__, "--stall-probe", str(cpu), str(LOOP_SECONDS)],
                               stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT,
                               env=dict(os.environ, PYTHONPATH=checkout_pythonpath())) for cpu in cpus]
    stalls = [[tuple(map(int, line.split())) for line in probe.communicate()[0].splitlines()] for probe in probes]
    if any(probe.returncode for probe in probes):
        raise RuntimeError("a stall probe failed; see its traceback above")
    period_ns, cycles = round(1e9 / RATE_HZ), LOOP_SECONDS * RATE_HZ
    figures: dict[str, float] = {}
    for cpu, own in zip(cpus, stalls, strict=True):
        missed = sum((end - start) // period_ns - 1 for start, end in own)
        figures[f"floor_cpu{cpu}_overrun_pct"] = 100.0 * missed / cycles
        figures[f"floor_cpu{cpu}_stalls"] = float(len(own))
    every = [stall for own in stalls for stall in own]
    figures["floor_longest_stall_ms"] = max(((end - start) / 1e6 for start, end in every), default=0.0)
    if len(stalls) == 2:
        figures["floor_stalls_on_both_cpus"] = float(sum(
            any(start < other_end and other_start < end for other_start, other_end in stalls[1])
            for start, end in stalls[0]))
    return figures


def loop_once(rate_hz: float = RATE_HZ, profile: cProfile.Profile | None = None) -> dict[str, float]:
    """One run: the empty loop (the machine's own floor), then the loop at `rate_hz` as long (60 s), moving,
    logging everything (through `STEWART_BENCH_LOG_WRITER`: the writer process, or a thread), sim over
    slcan-pty in its own process. Keys for 500 Hz; `loop_1khz` renames them. With `profile`, no empty loop,
    and every cycle's work runs under that profiler (its figures then include the profiler's cost)."""
    geometry = load_geometry(default_geometry_path())
    scheduling = enable_realtime(DEFAULT_PRIORITY)
    bare_p99, bare_overrun, bare_overruns = (bare_loop(BARE_SECONDS, rate_hz) if profile is None
                                             else (math.nan, math.nan, math.nan))
    with tempfile.TemporaryDirectory() as folder, \
            SimProcess(seed=0, extra_args=("--realtime", str(DEFAULT_PRIORITY))) as endpoints, \
            open_hardware(endpoints) as (_bus, legs, _cmm), \
            open_log_writer(Path(folder) / "loop.mcap") as log:
        config = ControllerConfig(rate_hz=rate_hz, stale_cycles=10**9, tracking_error_mm=1e9,  # measure only
                                  heartbeat_timeout_s=math.inf, max_stalls_per_min=10**9, max_stalled_fraction=1.0,
                                  max_stall_s=math.inf)
        with Controller(legs, geometry, log, config, keep_timing=True) as controller:
            controller.enable()
            time.sleep(1.0)
            if profile is not None:
                _profile_cycles(controller, profile)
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
            work_overruns, missed = stats.overruns - overruns0, stats.missed - missed0
        written, dropped = log.written, log.dropped
    figures = {
        "loop_500hz_p50_late_us": float(np.percentile(late, 50)),
        "loop_500hz_p99_late_us": float(np.percentile(late, 99)),
        "loop_500hz_max_late_us": float(late.max()),
        "loop_overrun_pct": 100.0 * (work_overruns + missed) / max(cycles, 1),
        "loop_work_overrun_pct": 100.0 * work_overruns / max(cycles, 1),
        "loop_missed_deadline_pct": 100.0 * missed / max(cycles, 1),
        "loop_bare_p99_late_us": bare_p99,
        "loop_bare_overrun_pct": bare_overrun,
        "loop_overrun_cycles": float(work_overruns + missed),
        "loop_bare_overrun_cycles": float(bare_overruns),
        "loop_cpu_pct": 100.0 * cpu / wall,
        "loop_cycles_per_s": cycles / wall,
        "loop_log_dropped": float(dropped),
    }
    print(f"[loop: {scheduling}; log writer: {LOG_WRITER}; {cycles} cycles in {wall:.1f} s; {written} messages logged, {dropped} dropped; "
          f"overruns {figures['loop_overrun_pct']:.3f} % ({work_overruns} work, {missed} missed), "
          f"empty loop {bare_overrun:.3f} %; p99 late {figures['loop_500hz_p99_late_us']:.2f} µs, empty loop {bare_p99:.2f} µs]",
          file=sys.stderr)
    return figures


def _profile_cycles(controller: Controller, profile: cProfile.Profile) -> None:
    """Every cycle's work from now on runs under `profile` (in the loop's thread, where it is called)."""
    update = controller.core.update

    def profiled(now_ns: int, late_ns: int = 0) -> None:
        profile.enable()
        try:
            update(now_ns, late_ns)
        finally:
            profile.disable()

    controller.core.update = profiled  # type: ignore[method-assign]


def loop_profile() -> dict[str, float]:
    """A cProfile of the loop's cycle work at 500 Hz (`STEWART_BENCH_LOOP_S` s, moving, logging through the
    writer process): the functions that take the most of it, on stderr; the work per cycle under the profiler,
    and without it in a run of the same length just before (the profiler's cost is the difference)."""
    plain = loop_once(RATE_HZ, profile=None)
    profile = cProfile.Profile()
    profiled = loop_once(RATE_HZ, profile=profile)
    stats = pstats.Stats(profile, stream=sys.stderr)
    cycles = profiled["loop_cycles_per_s"] * LOOP_SECONDS
    total_s = sum(row[2] for row in stats.stats.values())  # type: ignore[attr-defined]  # own times, summed
    stats.sort_stats("tottime").print_stats(PROFILE_ROWS)
    return {"loop_profile_cycle_us": 1e6 * total_s / max(cycles, 1.0),
            "loop_profile_cpu_pct": profiled["loop_cpu_pct"], "loop_unprofiled_cpu_pct": plain["loop_cpu_pct"],
            "loop_unprofiled_overrun_pct": plain["loop_overrun_pct"]}


def open_log_writer(path: Path) -> LogWriter | ProcessLogWriter:
    """The log writer that `STEWART_BENCH_LOG_WRITER` names."""
    if LOG_WRITER not in ("process", "thread"):
        raise SystemExit(f"STEWART_BENCH_LOG_WRITER={LOG_WRITER!r}: choose process or thread")
    return ProcessLogWriter(path) if LOG_WRITER == "process" else LogWriter(path)


def loop(rate_hz: float = RATE_HZ) -> dict[str, float]:
    """Medians over `STEWART_BENCH_LOOP_REPEATS` runs (default 3) of `loop_once`; the overrun range too.

    Overruns are cycles whose work ended after the next deadline plus deadlines skipped whole (a stall of the
    process). The empty loop's figure, measured in the same run, is the machine's own floor; the two ratios
    against it are per run, then their median. An overrun ratio against an empty loop with none is NaN (1 if
    the loop had none either): the median is over the other runs, and `loop_overrun_ratio_nan_runs` counts
    them; `loop_overrun_excess_pct` is the loop's overruns less the floor's. The p99 ratio's range over the runs is
    printed too: the empty loop's p99 moves most (alone on the machine, its wake-ups feel the VM's idle CPU).
    """
    runs = [loop_once(rate_hz) for _ in range(LOOP_REPEATS)]
    for run in runs:
        loop_pct, bare_pct = run["loop_overrun_pct"], run["loop_bare_overrun_pct"]
        run["loop_overrun_ratio_vs_bare"] = (loop_pct / bare_pct if bare_pct else 1.0 if not loop_pct else math.nan)
        run["loop_overrun_excess_pct"] = loop_pct - bare_pct
        run["loop_p99_ratio_vs_bare"] = run["loop_500hz_p99_late_us"] / max(run["loop_bare_p99_late_us"], 1e-9)
    figures = {key: float(np.nanmedian([run[key] for run in runs]) if any(not math.isnan(run[key]) for run in runs)
                          else math.nan) for key in runs[0]}
    overruns = [run["loop_overrun_pct"] for run in runs]
    p99_ratios = [run["loop_p99_ratio_vs_bare"] for run in runs]
    figures.update(loop_overrun_min_pct=min(overruns), loop_overrun_max_pct=max(overruns),
                   loop_p99_ratio_min_vs_bare=min(p99_ratios), loop_p99_ratio_max_vs_bare=max(p99_ratios),
                   loop_runs=float(len(runs)),
                   loop_overrun_ratio_nan_runs=float(sum(math.isnan(run["loop_overrun_ratio_vs_bare"]) for run in runs)),
                   loop_overrun_cycles_all_runs=sum(run["loop_overrun_cycles"] for run in runs),
                   loop_bare_overrun_cycles_all_runs=sum(run["loop_bare_overrun_cycles"] for run in runs))
    return figures


def loop_1khz() -> dict[str, float]:
    """`loop` at 1 kHz (empty loop at 1 kHz too); the same figures, named loop_1khz_*."""
    return {"loop_1khz_" + key.replace("loop_500hz_", "loop_").removeprefix("loop_"): value
            for key, value in loop(1000.0).items()}


def campaign_completion() -> dict[str, float]:
    """`STEWART_BENCH_CAMPAIGNS` (10) default `stewart run --sim` campaigns in a row, each in its own process:
    how many completed, the host stalls ridden through, the longest, the poses measured again and the median
    time a cycle's work took (from each run's log). `STEWART_BENCH_BUSY=1` runs a busy loop beside them;
    `STEWART_BENCH_KEEP_FAILED=DIR` keeps the logs of the campaigns that stopped there."""
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if BUSY_BESIDE else None
    completed, stalls, repeated, longest_ms, seconds, work_p50 = 0, 0, 0, 0.0, [], []
    try:
        with tempfile.TemporaryDirectory() as folder:
            for k in range(CAMPAIGNS):
                log = Path(folder) / f"run{k}.mcap"
                start = time.monotonic()
                result = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--sim", "-o", str(log),
                                         "--no-progress"], capture_output=True, text=True, cwd=REPO_ROOT)
                seconds.append(time.monotonic() - start)
                completed += result.returncode == 0
                contents = fmt.read_log(log, [fmt.TOPIC_EVENTS, fmt.TOPIC_TIMING]) if log.exists() else None
                events = [m.payload.get("message", "") for m in contents.topic(fmt.TOPIC_EVENTS)] if contents else []
                work_us = [m.payload["work_ns"] / 1e3 for m in contents.topic(fmt.TOPIC_TIMING)] if contents else []
                work_p50.append(float(np.median(work_us)) if work_us else math.nan)
                lengths = [float(m.group(1)) for e in events
                           if (m := re.match(r"host stall ridden through: ([0-9.]+) ms", e))]
                stalls += len(lengths)
                longest_ms = max([longest_ms, *lengths])
                repeated += sum(1 for e in events if "a host stall fell into its settle or measurement" in e)
                tail = (result.stderr.strip().splitlines() or [""])[-1]
                if result.returncode != 0 and KEEP_FAILED and log.exists():
                    Path(KEEP_FAILED).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(log, Path(KEEP_FAILED) / f"campaign-{k + 1}-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
                print(f"[campaign {k + 1}: exit {result.returncode}, {seconds[-1]:.0f} s, {len(lengths)} stalls "
                      f"ridden, longest {max(lengths, default=0.0):.1f} ms, cycle work p50 {work_p50[-1]:.0f} µs; "
                      f"{tail[:160]}]", file=sys.stderr)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return {"campaigns_run": float(CAMPAIGNS), "campaigns_completed": float(completed),
            "campaign_stalls_ridden": float(stalls), "campaign_longest_stall_ms": longest_ms,
            "campaign_poses_repeated": float(repeated), "campaign_seconds_p50": float(np.median(seconds)),
            "campaign_cycle_work_p50_us": float(np.nanmedian(work_p50)),
            "campaign_busy_loop_beside": float(BUSY_BESIDE)}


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


BENCHMARKS = {"loop": loop, "loop_1khz": loop_1khz, "loop_profile": loop_profile, "machine_floor": machine_floor,
              "mcap_write": mcap_write, "campaign_completion": campaign_completion}

if __name__ == "__main__" and sys.argv[1:2] == ["--stall-probe"]:  # one process of `machine_floor`
    for stall_start, stall_end in stall_probe(int(sys.argv[2]), float(sys.argv[3])):
        print(stall_start, stall_end)
