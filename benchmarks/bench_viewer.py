"""What seeing the rig costs the loop: the 500 Hz loop without /scene, with /scene at 30 Hz, and with the live
view serving a connected Foxglove WebSocket client (in its own process), alternated in one run.

`STEWART_BENCH_VIEWER_S` seconds per mode (default 30), `STEWART_BENCH_VIEWER_REPEATS` rounds (default 2);
medians over rounds, ratios against the loop without the scene from the same run.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.canopen import LegNetwork
from hil.log.writer import LogWriter
from hil.loop.controller import Controller, ControllerConfig
from hil.realtime import DEFAULT_PRIORITY, enable_realtime
from hil.session import SimProcess, open_hardware
from hil.view.viewer import LiveView, LogFanout, ScenePublisher
from kinematics import default_geometry_path, load_geometry

SECONDS = float(os.environ.get("STEWART_BENCH_VIEWER_S", "30"))
REPEATS = int(os.environ.get("STEWART_BENCH_VIEWER_REPEATS", "2"))
MODES = ("none", "scene", "live")
REPO_ROOT = Path(__file__).resolve().parents[1]
# a Foxglove WebSocket client in its own process, subscribed to every topic (the live-view test's client)
CLIENT = ("import asyncio, sys; from tests.hil.test_hil_live import watch; "
          "print(sum(map(len, asyncio.run(watch(sys.argv[1], float(sys.argv[2]), None)).values())))")


def one_mode(mode: str, legs: LegNetwork, folder: Path) -> dict[str, float]:
    """SECONDS of the loop, moving, logging, in `mode`; lateness p99 (µs), overrun %, messages a viewer got."""
    geometry = load_geometry(default_geometry_path())
    config = ControllerConfig(rate_hz=500.0, stale_cycles=10**9, tracking_error_mm=1e9, heartbeat_timeout_s=math.inf,
                              max_stalls_per_min=10**9, max_stalled_fraction=1.0, max_stall_s=math.inf)
    live = LiveView("127.0.0.1", 0) if mode == "live" else None
    client = subprocess.Popen([sys.executable, "-c", CLIENT, live.url, str(SECONDS + 2)], stdout=subprocess.PIPE,
                              text=True, cwd=REPO_ROOT) if live is not None else None
    try:
        with contextlib.ExitStack() as stack:
            log = LogFanout(stack.enter_context(LogWriter(folder / f"{mode}.mcap")), live)
            controller = stack.enter_context(Controller(legs, geometry, log, config, keep_timing=True))
            if mode != "none":
                stack.enter_context(ScenePublisher(log, geometry, controller, legs.drive_states))
            controller.enable()
            time.sleep(1.0)
            stats = controller.stats
            first, overruns0, missed0 = len(stats.lateness_ns), stats.overruns, stats.missed
            start, move = time.monotonic(), 0
            while time.monotonic() - start < SECONDS:
                move += 1
                controller.move_to(geometry.home + np.array([80.0 * (-1) ** move, 0, 60.0 * (move % 3 - 1),
                                                             0, 0.05, 0]))
                controller.wait_settled(10.0)
            late = np.array(stats.lateness_ns[first:]) / 1e3
            overruns = stats.overruns - overruns0 + stats.missed - missed0
    finally:
        received = float(client.communicate(timeout=60)[0].strip() or 0) if client is not None else 0.0
        if live is not None:
            live.close()
    return {"p99_late_us": float(np.percentile(late, 99)), "overrun_pct": 100.0 * overruns / max(len(late), 1),
            "viewer_messages": received}


def viewer() -> dict[str, float]:
    """The three modes alternated REPEATS times against one sim process; medians and ratios against 'none'."""
    enable_realtime(DEFAULT_PRIORITY)
    runs: dict[str, list[dict[str, float]]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory() as folder, \
            SimProcess(seed=0, extra_args=("--realtime", str(DEFAULT_PRIORITY))) as endpoints, \
            open_hardware(endpoints) as (_bus, legs, _cmm):
        for _ in range(REPEATS):
            for mode in MODES:
                runs[mode].append(one_mode(mode, legs, Path(folder)))
                print(f"[viewer {mode}: {runs[mode][-1]}]", file=sys.stderr)
    figures: dict[str, float] = {}
    for mode in MODES:
        for key in runs[mode][0]:
            figures[f"viewer_{mode}_{key}"] = float(np.median([r[key] for r in runs[mode]]))
    for mode in ("scene", "live"):
        figures[f"viewer_{mode}_p99_ratio_vs_none"] = figures[f"viewer_{mode}_p99_late_us"] / max(
            figures["viewer_none_p99_late_us"], 1e-9)
        figures[f"viewer_{mode}_overrun_minus_none_pct"] = figures[f"viewer_{mode}_overrun_pct"] - \
            figures["viewer_none_overrun_pct"]
    return figures


BENCHMARKS = {"viewer": viewer}
