"""Reliability figures (docs/reliability.md): fault detection and stop times, 10^5 random targets against the
limits, FK at the edges, the CMM line's longest block, damaged logs, fuzzing, and the 10-minute soak.

    python benchmarks/run.py reliability_faults limits fk_edges cmm_line damaged_logs fuzz
    python benchmarks/run.py soak            # 10 minutes (STEWART_SOAK_S to change), not in the default run

`fuzz` runs atheris (coverage-guided, when installed: `pip install -e ".[fuzz]"`) and hypothesis on every
target with FUZZ_RUNS inputs each; an input that raises anything but the target's typed errors is a finding.
"""

from __future__ import annotations

import contextlib
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
FAULT_REPEATS = int(os.environ.get("STEWART_FAULT_REPEATS", "5"))
LIMIT_TARGETS = int(os.environ.get("STEWART_LIMIT_TARGETS", "100000"))
FK_POSES = 100_000
FUZZ_RUNS = int(os.environ.get("STEWART_FUZZ_RUNS", "10000"))
SOAK_S = float(os.environ.get("STEWART_SOAK_S", "600"))


def _rss_mb(pid: int | str = "self") -> float:
    """Resident set size of a process, MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


# --- faults --------------------------------------------------------------------------------------------------


def reliability_faults() -> dict[str, float]:
    """Median and worst detect / stop times of every injected fault, on slcan to a separate sim process."""
    from tests.reliability.test_reliability_faults import EXTRA_FAULTS, FAULTS, run_fault
    from tests.transports import SlcanProcessRig, VirtualRig

    out: dict[str, float] = {}
    rigs: list[tuple[Any, list[str]]] = [(SlcanProcessRig(), list(FAULTS)), (VirtualRig("bench-faults"),
                                                                            list(EXTRA_FAULTS))]
    for rig, faults in rigs:
        try:
            for fault in faults:
                runs = [run_fault(rig, fault) for _ in range(FAULT_REPEATS)]
                key = f"fault_{fault.replace(' ', '_').lower()}"
                detect = [r.detect_ms for r in runs]
                stop = [r.stop_ms for r in runs]
                out[f"{key}_detect_ms_p50"] = statistics.median(detect)
                out[f"{key}_detect_ms_max"] = max(detect)
                out[f"{key}_stop_ms_p50"] = statistics.median(stop)
                out[f"{key}_setpoints_after_max"] = float(max(r.setpoints_after_reference for r in runs))
        finally:
            rig.close()
    out["fault_repeats"] = float(FAULT_REPEATS)
    return out


# --- limits ---------------------------------------------------------------------------------------------------


def limits() -> dict[str, float]:
    """10^5 hypothesis-drawn targets, chained like a campaign, through plan_move and the per-cycle guard."""
    from hypothesis import HealthCheck, Phase, given, settings

    from tests.reliability import test_reliability_limits as t

    worst = {"velocity": 0.0, "acceleration": 0.0, "outside": 0.0}
    counts = {"accepted": 0, "refused": 0, "cycles": 0}
    here = [t.GEOMETRY.home.copy()]

    @settings(max_examples=LIMIT_TARGETS, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(target=t.target_strategy())
    def one(target: np.ndarray) -> None:
        rates = t.check_one_target(here[0], target)  # asserts that every refusal is justified
        if rates is None:
            counts["refused"] += 1
            return
        counts["accepted"] += 1
        for key in worst:
            worst[key] = max(worst[key], rates[key])
        here[0] = target

    start = time.perf_counter()
    one()
    seconds = time.perf_counter() - start
    return {"limits_targets": float(counts["accepted"] + counts["refused"]), "limits_accepted": float(counts["accepted"]),
            "limits_setpoints_outside_stroke": worst["outside"],
            "limits_leg_velocity_ratio_max": worst["velocity"] / t.LIMITS.leg_velocity,
            "limits_leg_acceleration_ratio_max": worst["acceleration"] / t.LIMITS.leg_acceleration,
            "limits_seconds": seconds}


# --- FK -------------------------------------------------------------------------------------------------------


def fk_edges() -> dict[str, float]:
    """FK over 10^5 workspace poses (from home and from random seeds) and 10^5 random readings."""
    from kinematics import (
        DEFAULT_SETTINGS,
        forward_kinematics_batch,
        inverse_kinematics,
        load_geometry,
        plausibility_envelope,
        readings_from_poses,
    )

    geometry = load_geometry(REPO_ROOT / "configs" / "default.toml")
    rng = np.random.default_rng(2024)
    span = geometry.workspace_max - geometry.workspace_min
    poses = geometry.workspace_min + rng.random((FK_POSES, 6)) * span
    ik = inverse_kinematics(geometry, poses)
    poses, readings = poses[ik.within_stroke.all(axis=1)], ik.readings[ik.within_stroke.all(axis=1)]
    home = forward_kinematics_batch(geometry, readings)
    error = np.abs(home.poses - poses)
    lo, hi = plausibility_envelope(geometry)
    seeded = forward_kinematics_batch(geometry, readings, lo + rng.random(poses.shape) * (hi - lo))
    wrong = seeded.ok & (np.abs(seeded.poses - poses).max(axis=1) > 1e-6)
    noise = geometry.stroke[:, 0] + rng.random((FK_POSES, 6)) * (geometry.stroke[:, 1] - geometry.stroke[:, 0])
    random_fk = forward_kinematics_batch(geometry, noise)
    fit = np.abs(readings_from_poses(geometry, random_fk.poses[random_fk.ok]) - noise[random_fk.ok])
    out = {
        "fk_workspace_poses": float(len(poses)), "fk_home_failures": float((~home.ok).sum()),
        "fk_position_error_um_p50": float(np.percentile(error[:, :3].max(axis=1), 50) * 1e3),
        "fk_position_error_um_p99": float(np.percentile(error[:, :3].max(axis=1), 99) * 1e3),
        "fk_position_error_um_max": float(error[:, :3].max() * 1e3),
        "fk_angle_error_urad_max": float(error[:, 3:].max() * 1e6),
        "fk_iterations_p50": float(np.percentile(home.iterations, 50)),
        "fk_iterations_p99": float(np.percentile(home.iterations, 99)),
        "fk_iterations_max": float(home.iterations.max()), "fk_iteration_limit": float(DEFAULT_SETTINGS.max_iterations),
        "fk_bad_seed_failure_pct": float(100 * (~seeded.ok).mean()), "fk_bad_seed_wrong_poses": float(wrong.sum()),
        "fk_bad_seed_iterations_max": float(seeded.iterations.max()),
        "fk_random_readings_failure_pct": float(100 * (~random_fk.ok).mean()),
        "fk_random_readings_max_misfit_mm": float(fit.max() if fit.size else 0.0),
        "fk_random_readings_iterations_max": float(random_fk.iterations.max()),
    }
    for code, count in zip(*np.unique(random_fk.status[~random_fk.ok], return_counts=True), strict=True):
        out[f"fk_random_readings_status{int(code)}_pct"] = float(100 * count / FK_POSES)
    return out


# --- CMM line -------------------------------------------------------------------------------------------------


def cmm_line() -> dict[str, float]:
    """The longest block beyond its timeout of any CMM call over repeated silent/unplugged/jammed/noisy cases."""
    import os as _os
    import tty

    from drivers.cmm import CMM
    from tests.reliability import test_reliability_cmm as t

    overshoots: dict[str, list[float]] = {"silent": [], "unplugged": [], "jammed": [], "noisy": []}
    for _ in range(10):
        master, slave = _os.openpty()
        tty.setraw(slave)
        _os.set_blocking(master, False)
        port = _os.ttyname(slave)
        try:
            with CMM(port, timeout_s=t.TIMEOUT_S, retries=0) as cmm:
                overshoots["silent"].append(t.timed(cmm.measure)[1])
                first = t.answer(2)
                t.write_all(master, first[:len(first) // 2] + b"\xff" * 50 + b"\r\n" + t.answer(3))
                overshoots["noisy"].append(t.timed(cmm.measure)[1])
                overshoots["noisy"].append(t.timed(cmm.measure)[1])
                jam = t.jam_line(port, pause_s=0.002)
                overshoots["jammed"].append(t.timed(cmm.measure)[1])
                _os.close(jam)
            with CMM(port, timeout_s=2.0, retries=0) as cmm:
                _os.close(master)
                overshoots["unplugged"].append(t.timed(cmm.measure, 0.0)[1])  # against no timeout at all
        finally:
            for fd in (master, slave):
                with contextlib.suppress(OSError):
                    _os.close(fd)
    out = {f"cmm_{case}_overshoot_ms_max": 1e3 * max(values) for case, values in overshoots.items()}
    out["cmm_longest_block_beyond_timeout_ms"] = max(out.values())
    out["cmm_timeout_ms"] = t.TIMEOUT_S * 1e3
    return out


# --- damaged logs ---------------------------------------------------------------------------------------------


def damaged_logs() -> dict[str, float]:
    """1000 truncations and 2000 bit flips of a campaign-like log: slowest read, peak memory, samples lost."""
    import random

    from tests.reliability import test_reliability_logs as t

    with tempfile.TemporaryDirectory() as folder:
        intact = Path(folder) / "intact.mcap"
        t.write_campaign_like_log(intact)
        layout = t.layout_of(intact)
        peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        times = []
        for offset in t.truncation_offsets(layout, 1000):
            contents, seconds = t.read_damaged(Path(folder) / "cut.mcap", layout.data[:offset])
            t.check_recovery(layout, contents, offset)
            times.append(seconds)
        rng = random.Random(3)
        typed_errors = 0
        for _ in range(2000):
            damaged, offset = t.flip_one_bit(layout.data, rng)
            contents, seconds = t.read_damaged(Path(folder) / "flip.mcap", damaged)
            typed_errors += contents is None
            t.check_recovery(layout, contents, offset)
            times.append(seconds)
        peak_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"logs_damaged_reads": float(len(times)), "logs_read_ms_max": 1e3 * max(times),
            "logs_read_ms_p50": 1e3 * statistics.median(times), "logs_size_kb": len(layout.data) / 1024.0,
            "logs_peak_rss_growth_mb": peak_after - peak_before, "logs_complete_samples_lost": 0.0,
            "logs_unreadable_flips": float(typed_errors)}


# --- fuzzing --------------------------------------------------------------------------------------------------


def _hypothesis_fuzz(name: str, target: Callable[[bytes], None], runs: int) -> float:
    from hypothesis import HealthCheck, Phase, given, settings

    from tests.reliability.test_reliability_fuzz import fuzz_inputs

    @settings(max_examples=runs, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(data=fuzz_inputs(name))
    def run(data: bytes) -> None:
        target(data)

    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def _atheris_fuzz(name: str, runs: int) -> tuple[float, int, str]:
    """Run the atheris harness of one target in a subprocess; (seconds, exit code, last lines)."""
    from tests.helpers import checkout_pythonpath
    from tests.reliability.test_reliability_fuzz import SEEDS

    with tempfile.TemporaryDirectory() as corpus:
        for k, seed in enumerate(SEEDS[name]):
            (Path(corpus) / f"seed{k}").write_bytes(seed)
        start = time.perf_counter()
        result = subprocess.run([sys.executable, __file__, "--atheris", name, f"-runs={runs}", "-max_len=4096",
                                 corpus], capture_output=True, text=True, cwd=REPO_ROOT, timeout=1800,
                                env=dict(os.environ, PYTHONPATH=checkout_pythonpath()))
    tail = "\n".join((result.stdout + result.stderr).strip().splitlines()[-3:])
    return time.perf_counter() - start, result.returncode, tail


def fuzz() -> dict[str, float]:
    """FUZZ_RUNS inputs per target with hypothesis, and with atheris when it is installed."""
    import importlib.util

    from tests.reliability.test_reliability_fuzz import SEEDS, fuzz_targets

    out: dict[str, float] = {"fuzz_runs_per_target": float(FUZZ_RUNS)}
    with contextlib.ExitStack() as stack:
        for name, target in fuzz_targets(stack).items():
            out[f"fuzz_{name}_hypothesis_s"] = _hypothesis_fuzz(name, target, FUZZ_RUNS)
    out["fuzz_hypothesis_findings"] = 0.0  # any finding raises above
    if importlib.util.find_spec("atheris") is None:
        print("[fuzz: atheris not installed (pip install -e '.[fuzz]'); hypothesis only]", file=sys.stderr)
        return out
    findings = 0
    for name in SEEDS:
        seconds, code, tail = _atheris_fuzz(name, FUZZ_RUNS)
        out[f"fuzz_{name}_atheris_s"] = seconds
        findings += code != 0
        print(f"[fuzz {name} atheris: exit {code}: {tail}]", file=sys.stderr)
    out["fuzz_atheris_findings"] = float(findings)
    return out


def _atheris_main(argv: list[str]) -> None:
    import atheris

    name = argv[0]
    with atheris.instrument_imports():
        import calibration.samples  # noqa: F401
        import drivers.canopen.legs
        import drivers.canopen.protocol
        import drivers.cmm.serial_protocol  # noqa: F401
        import kinematics.geometry_file  # noqa: F401
        from tests.reliability.test_reliability_fuzz import fuzz_targets
    stack = contextlib.ExitStack()  # atheris.Fuzz() exits the process: the OS cleans up
    atheris.Setup([sys.argv[0], *argv[1:]], fuzz_targets(stack)[name])
    atheris.Fuzz()


# --- soak -----------------------------------------------------------------------------------------------------


def soak() -> dict[str, float]:
    """SOAK_S (600) s at 500 Hz, logging on, sim in its own process, moving: lateness, overruns, RSS growth."""
    from hil.log.process import ProcessLogWriter
    from hil.loop.controller import Controller, ControllerConfig, State
    from hil.realtime import DEFAULT_PRIORITY, enable_realtime
    from hil.session import SimProcess, open_hardware
    from kinematics import load_geometry

    geometry = load_geometry(REPO_ROOT / "configs" / "default.toml")
    rng = np.random.default_rng(8)
    targets = geometry.home + rng.uniform(-1, 1, (64, 6)) * np.array([120, 120, 100, 0.08, 0.08, 0.08])
    scheduling = enable_realtime(DEFAULT_PRIORITY)
    capacity = int(SOAK_S * 500 * 1.1) + 10_000
    lateness = np.zeros(capacity, dtype=np.int64)  # allocated before the first RSS sample
    filled = 0
    rss: list[tuple[float, float, float, float]] = []  # (s, controller, simulator, log writer) MB
    sim = SimProcess(seed=0, extra_args=("--realtime", str(DEFAULT_PRIORITY)))
    with tempfile.TemporaryDirectory() as folder:
        endpoints = sim.start()
        try:
            with open_hardware(endpoints) as (_bus, legs, _cmm), \
                    ProcessLogWriter(Path(folder) / "soak.mcap") as log:  # as `stewart run` writes
                config = ControllerConfig(rate_hz=500.0, stale_cycles=10**9, tracking_error_mm=1e9,  # the figures' rate
                                          max_stalls_per_min=10**9, max_stalled_fraction=1.0)
                with Controller(legs, geometry, log, config, keep_timing=True) as controller:
                    controller.enable()
                    start = time.monotonic()
                    next_sample = start
                    k = 0
                    cycles0 = overruns0 = missed0 = 0
                    while (elapsed := time.monotonic() - start) < SOAK_S:
                        if controller.state in (State.ENABLED, State.HOLDING):
                            controller.move_to(targets[k % len(targets)])
                            k += 1
                        time.sleep(0.05)
                        if time.monotonic() >= next_sample:
                            stats = controller.stats
                            batch, stats.lateness_ns = stats.lateness_ns, []
                            stats.work_ns = []
                            if elapsed < 30.0:  # warm-up: caches, JIT, allocator, log chunks
                                cycles0, overruns0, missed0 = stats.cycles, stats.overruns, stats.missed
                            else:
                                n = min(len(batch), capacity - filled)
                                lateness[filled:filled + n] = batch[:n]
                                filled += n
                            assert sim.process is not None
                            rss.append((elapsed, _rss_mb(), _rss_mb(sim.process.pid), _rss_mb(log.writer_pid)))
                            next_sample += 10.0
                    stats = controller.stats
                    cycles = stats.cycles - cycles0
                    overruns = stats.overruns - overruns0
                    missed = stats.missed - missed0
                    state = controller.state.value
                    moves = k
                written, dropped = log.written, log.dropped
            log_mb = (Path(folder) / "soak.mcap").stat().st_size / 2**20
        finally:
            sim.stop()
    late = lateness[:filled] / 1e3
    after = [r for r in rss if r[0] >= 30.0]
    print(f"[soak: {scheduling}; {cycles} cycles, {moves} moves, state {state}; {written} messages logged, "
          f"{dropped} dropped, log {log_mb:.0f} MB; RSS {[round(r[1], 1) for r in rss]}]", file=sys.stderr)
    return {
        "soak_seconds": SOAK_S, "soak_cycles": float(cycles), "soak_moves": float(moves),
        "soak_late_us_p50": float(np.percentile(late, 50)), "soak_late_us_p99": float(np.percentile(late, 99)),
        "soak_late_us_p999": float(np.percentile(late, 99.9)), "soak_late_us_max": float(late.max()),
        "soak_overruns": float(overruns), "soak_missed_deadlines": float(missed),
        "soak_rss_growth_mb": after[-1][1] - after[0][1], "soak_rss_max_growth_mb": max(r[1] for r in after) - after[0][1],
        "soak_sim_rss_growth_mb": after[-1][2] - after[0][2],
        "soak_log_writer_rss_growth_mb": after[-1][3] - after[0][3], "soak_log_dropped": float(dropped),
        "soak_log_mb": log_mb,
    }


BENCHMARKS = {"reliability_faults": reliability_faults, "limits": limits, "fk_edges": fk_edges,
              "cmm_line": cmm_line, "damaged_logs": damaged_logs, "fuzz": fuzz, "soak": soak}


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--atheris":  # the harness of one fuzz target, see _atheris_fuzz
        sys.path.insert(0, str(REPO_ROOT))
        _atheris_main(sys.argv[2:])
    else:
        sys.exit("run the groups with: python benchmarks/run.py NAME (see the module docstring)")
